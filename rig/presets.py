"""Named config presets: dotted schema keys and values, applied as `--set` items.

FIG1_CONTROLLER holds the paper's Fig 1 landing values (Section V): k = 10, omega* = 0.5 1/s,
|Delta_z|max = 0.9 N, and the pure eq 25 law (no final approach). `rig experiment fig1` uses it.
"""

from __future__ import annotations

from typing import Any

FIG1_CONTROLLER: dict[str, Any] = {
    "controller.landing.k": 10.0,
    "controller.landing.omega_star": 0.5,
    "controller.landing.disturbance_bound": 0.9,
    "controller.landing.final_height": 0.0,
}


def as_sets(preset: dict[str, Any]) -> list[str]:
    """The preset as `--set KEY=VALUE` items (rig.config.load(sets=...))."""
    return [f"{key}={value!r}" for key, value in preset.items()]
