"""Self-induced oscillation detector after de Croon (2016), "Monocular distance estimation with
optical flow maneuvers and efference copies: a stability-based strategy".

With a fixed gain, a divergence (w_z) loop sampled at a finite rate with delay becomes unstable
below a height set by the gain (for eq 25 at period Δt, roughly where k Δt / h reaches 2). The
onset shows as a growing covariance between the thrust command and the measured divergence.
Over a sliding window of duration `window` (s):

    cov = mean((u_z - mean u_z) (w_z - mean w_z))   (N/s)
    metric = |cov| / threshold                      (1), detected when metric >= 1

For eq 25 alone u_z - m g = m k (w_z - ω*), so cov = m k var(w_z): the default threshold 0.5 N/s is
a flow standard deviation of about 0.24 1/s at m = 0.85 kg, k = 10 1/s. The metric is 0 until the
window is full (span >= 0.9 window and at least 4 samples).
"""

from __future__ import annotations

from collections import deque


class OscillationDetector:
    def __init__(self, window: float = 1.0, threshold: float = 0.5) -> None:
        if not (window > 0.0 and threshold > 0.0):
            raise ValueError(f"window and threshold must be positive, got {window}, {threshold}")
        self.window = window  # (s)
        self.threshold = threshold  # (N/s)
        self._samples: deque[tuple[float, float, float]] = deque()

    def reset(self) -> None:
        self._samples.clear()

    def push(self, t: float, u_z: float, w_z: float) -> None:
        """Add one (time, thrust command u_z in N, divergence w_z in 1/s) sample."""
        if self._samples and t <= self._samples[-1][0]:
            return
        self._samples.append((t, u_z, w_z))
        while self._samples and self._samples[0][0] < t - self.window:
            self._samples.popleft()

    @property
    def covariance(self) -> float:
        """cov(u_z, w_z) over the window (N/s); 0 until the window is full."""
        s = self._samples
        if len(s) < 4 or s[-1][0] - s[0][0] < 0.9 * self.window:
            return 0.0
        n = len(s)
        mu = sum(x[1] for x in s) / n
        mw = sum(x[2] for x in s) / n
        return sum((x[1] - mu) * (x[2] - mw) for x in s) / n

    @property
    def metric(self) -> float:
        return abs(self.covariance) / self.threshold

    @property
    def detected(self) -> bool:
        return self.metric >= 1.0
