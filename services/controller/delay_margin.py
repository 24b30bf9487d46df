"""Delay margin of the landing loops, measured online (docs/theory.md sections 3-4).

Eq 25 on w_z = -hdot/h (eq 23) linearises to m hddot = -m (k/h) hdot (eq 29): a loop with gain k/h
on hdot. With a loop delay τ it keeps phase margin only while (k/h) τ < π/2, i.e. above

    h* = 2 k τ / π                                                               (T5)

and the lateral eq 8 in landing, m v' = -(k_P/h) v(t - τ_lat), above h*_lat = 2 k_P τ_lat / (π m)
(T12), where τ_lat adds the attitude loop's lag to τ. Below these heights the paper's fixed-gain
laws oscillate (its Fig 3). In lockstep τ is small and fixed; in real time it is larger and varies
with the machine's load (frame age, hops, executor waits), so the controller measures it:

    τ = q90(t - stamp of the flow used, over the last `window` s)   the flow's age at use
        + T/2                                                        the controller's zero-order hold
        + T_frame/2                                                  a flow measured between two frames
                                                                     is centred half an interval
                                                                     before its stamp (T7)

T_frame is the median spacing of the flow stamps (for an instantaneous oracle sample this term is
an overestimate: on the safe side). With it:

* the final approach (a constant-gain speed loop, controller.py) begins above safety * h*, and its
  gain k_f is kept below π / (2 safety τ) (the settled speed g f / k_f kept);
* below safety * h*_lat the lateral proportional term is scaled by h_est / (safety h*_lat), which
  turns k_P w = k_P v / h into the constant velocity gain k_P / (safety h*_lat), and the lateral
  integral is held (a constant k_I I, the disturbance estimate of hover, eq 8).
"""

from __future__ import annotations

import math
from collections import deque

PERCENTILE = 0.9  # of the flow ages in the window: robust to a single late frame, not to a busy machine


def quantile(values: list[float], q: float) -> float:
    """The q-quantile (0..1) of values by linear interpolation between order statistics."""
    if not values:
        raise ValueError("quantile of no values")
    s = sorted(values)
    pos = q * (len(s) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (pos - lo) * (s[hi] - s[lo])


def margin_height(gain: float, tau: float) -> float:
    """h* = 2 k τ / π (m) for a loop gain k / h on hdot (1/s) and a delay τ (s) (T5)."""
    return 2.0 * gain * tau / math.pi  # T5


class DelayMargin:
    """Running estimate of the loop delay τ and the heights that keep phase margin (module doc)."""

    def __init__(self, period: float, window: float = 3.0, safety: float = 1.5, attitude_lag: float = 0.07,
                 min_samples: int = 5) -> None:
        for name, value in (("period", period), ("window", window)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not (math.isfinite(safety) and safety >= 1.0):
            raise ValueError(f"safety must be finite and >= 1, got {safety!r}")
        if not (math.isfinite(attitude_lag) and attitude_lag >= 0.0):
            raise ValueError(f"attitude_lag must be finite and >= 0, got {attitude_lag!r}")
        self.period = period  # (s) controller period T
        self.window = window  # (s)
        self.safety = safety  # (1) factor on h*
        self.attitude_lag = attitude_lag  # (s) added to τ for the lateral loop
        self.min_samples = min_samples
        self._ages: deque[tuple[float, float]] = deque()  # (t, age at use)
        self._spacings: deque[tuple[float, float]] = deque()  # (t, stamp - previous stamp)
        self._last_stamp: float | None = None

    def reset(self) -> None:
        self._ages.clear()
        self._spacings.clear()
        self._last_stamp = None

    def observe(self, t: float, stamp: float) -> None:
        """One controller step at time t using the flow sample stamped `stamp` (both s, node clock)."""
        age = t - stamp
        if not math.isfinite(age):
            return
        self._ages.append((t, max(age, 0.0)))
        if self._last_stamp is not None and stamp > self._last_stamp:
            self._spacings.append((t, stamp - self._last_stamp))
        if self._last_stamp is None or stamp > self._last_stamp:
            self._last_stamp = stamp
        for q in (self._ages, self._spacings):
            while q and q[0][0] < t - self.window:
                q.popleft()

    @property
    def ready(self) -> bool:
        """Enough samples in the window for an estimate."""
        return len(self._ages) >= self.min_samples

    @property
    def flow_age(self) -> float:
        """(s) the PERCENTILE quantile of the flow's age at use over the window; nan until ready."""
        if not self.ready:
            return math.nan
        return quantile([a for _, a in self._ages], PERCENTILE)

    @property
    def frame_interval(self) -> float:
        """(s) median spacing of the flow stamps used (0 before two distinct samples)."""
        if not self._spacings:
            return 0.0
        return quantile([s for _, s in self._spacings], 0.5)

    @property
    def tau(self) -> float:
        """(s) loop delay τ = flow age at use + T/2 + T_frame/2 (T7); nan until ready."""
        return self.flow_age + 0.5 * self.period + 0.5 * self.frame_interval  # T7

    def final_height(self, k: float) -> float:
        """(m) safety * 2 k τ / π: below it eq 25 (gain k/h) has lost its phase margin; 0 until ready."""
        tau = self.tau
        return self.safety * margin_height(k, tau) if math.isfinite(tau) else 0.0

    def lateral_height(self, kp: float, mass: float) -> float:
        """(m) safety * 2 k_P (τ + attitude_lag) / (π m), the lateral eq 8's margin height (T12); 0 until ready."""
        tau = self.tau
        return self.safety * margin_height(kp / mass, tau + self.attitude_lag) if math.isfinite(tau) else 0.0

    def final_gains(self, fraction: float, speed_gain: float) -> tuple[float, float]:
        """(f, k_f) of the final approach's speed loop u_z = m g (1 - f) + m k_f w_z h_est: k_f at most
        π / (2 safety τ), the speed loop's own delay margin (gain k_f on hdot), with f scaled alike so
        that the settled speed g f / k_f is kept."""
        tau = self.tau
        if not (math.isfinite(tau) and tau > 0.0) or speed_gain <= 0.0:
            return fraction, speed_gain
        k_max = math.pi / (2.0 * self.safety * tau)
        if speed_gain <= k_max:
            return fraction, speed_gain
        return fraction * k_max / speed_gain, k_max

    def lateral_scale(self, h_est: float, kp: float, mass: float) -> float:
        """Factor (0..1] on the lateral k_P term at the estimated height h_est (m): min(1, h_est / h*_lat)."""
        h_lat = self.lateral_height(kp, mass)
        if not h_lat > 0.0 or not math.isfinite(h_est):
            return 1.0
        return min(1.0, max(h_est, 0.0) / h_lat)
