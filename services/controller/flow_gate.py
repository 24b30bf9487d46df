"""Innovation gate on the flow: one bad sample does not reach the thrust command.

Each healthy sample w is compared, per axis, with the flow the velocity estimate predicts at its
exposure time, ŵ = r(s) / h_pred (r: relative velocity from the IMU since the last sample,
velocity_estimate.py; h_pred: eq 35's h_est carried to s on r). A sample is accepted when

    |w_i - ŵ_i| <= bound      (1/s, each axis)

and otherwise dropped as if it had not arrived: the laws keep the previous sample (zero-order
hold) and neither eq 34 nor the velocity estimate sees it. What a sample can do to the thrust is
therefore bounded: eq 25 moves u_z by m k per unit of w_z and eq 8 moves u by kP per unit of w
(plus kI per unit of ∫w), so an accepted sample's command is within m k (bound + |ŵ - w_true|)
of the command the true sample would give, and a rejected one gives the command of the previous
sample. With the defaults (bound 0.5 1/s, m = 0.85 kg, k = 6 1/s) that is 2.6 N on u_z, where a
spike of w_z = 6.18 1/s at w_z ≈ 0.3 would move it by 30 N (the thrust limit).

The deck is the one thing the prediction cannot know: in the final approach the IMU does not see
the impact (a sample misses it), so at touchdown its estimate keeps descending while the flow says
the descent stopped. There the controller exempts the vertical axis of a sample whose relative speed
|w_z| h_est is below CONTACT_SPEED (controller.py): its w_z can move u_z by at most m k_f
CONTACT_SPEED (0.17 N), and its lateral axes are gated as any sample's.

A real change must not be locked out: `gate_rejections` consecutive rejections are a flow
problem (the failsafe takes over, and resumes once the flow is consistent again).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from protocol.schema_fields import schema_field


@dataclass(frozen=True)
class FlowGateConfig:
    gate: float = schema_field("controller.failsafe", 0.5)  # (1/s) bound per axis; inf = off
    gate_rejections: int = schema_field("controller.failsafe", 3)  # consecutive ones: a flow problem

    def __post_init__(self) -> None:
        if not self.gate > 0.0:
            raise ValueError(f"gate must be positive, got {self.gate!r}")
        if not (isinstance(self.gate_rejections, int) and self.gate_rejections >= 1):
            raise ValueError(f"gate_rejections must be an integer >= 1, got {self.gate_rejections!r}")


class FlowGate:
    """Counts consecutive and total rejections; see the module doc."""

    def __init__(self, config: FlowGateConfig | None = None) -> None:
        self.config = config if config is not None else FlowGateConfig()
        self.consecutive = 0
        self.rejected = 0
        self.accepted = 0
        self.last_innovation = 0.0  # (1/s) largest |w_i - ŵ_i| of the last sample checked
        self.exempted = 0  # samples outside the bound accepted as exempt (check)
        self.last_exempt = False
        self._worst = 0.0

    def innovation(self, w: Sequence[float], predicted: Sequence[float]) -> float:
        return max(abs(float(a) - float(b)) for a, b in zip(w, predicted, strict=True))

    def check(self, w: Sequence[float], predicted: Sequence[float], exempt_z: bool = False) -> bool:
        """True: accept the sample. Updates the counters. exempt_z: the controller knows the vertical
        axis to be right where the prediction is not (the deck stopped the descent); the sample is
        accepted when its lateral axes are inside the bound, counted in `exempted` when its vertical
        one is not (`last_exempt`: this one was)."""
        d = self.innovation(w, predicted)
        self.last_innovation = d
        unbounded = not math.isfinite(self.config.gate)
        inside = d <= self.config.gate or unbounded
        lateral = inside or (exempt_z and self.innovation(w[:2], predicted[:2]) <= self.config.gate)
        self.last_exempt = lateral and not inside
        self.exempted += self.last_exempt
        if lateral:
            self.accepted += 1
            self.consecutive = 0
            self._worst = 0.0
            return True
        self.rejected += 1
        self.consecutive += 1
        self._worst = max(self._worst, d)
        return False

    def reset(self) -> None:
        """Forget the current run of rejections (the failsafe took over)."""
        self.consecutive = 0
        self._worst = 0.0

    @property
    def problem(self) -> str:
        """"" or why the flow counts as unusable: too many rejections in a row."""
        if self.consecutive < self.config.gate_rejections:
            return ""
        return (f"flow rejected by the innovation gate: {self.consecutive} samples in a row "
                f"(|w - w_predicted| up to {self._worst:.2f} > {self.config.gate:.2f} 1/s)")
