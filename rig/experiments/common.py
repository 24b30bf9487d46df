"""Shared pieces of the experiments: configs, windows, figures."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from rig.config import load


def experiment_config(base_sets: list[str], user_sets: list[str], clock: str) -> dict[str, Any]:
    cfg = load(None, [*base_sets, *user_sets])
    cfg["run"]["clock"] = clock
    return cfg


def whole_periods(t: np.ndarray, period: float | None) -> np.ndarray:
    """Trim a time window to a whole number of deck periods (removes most of the deck's periodic
    contribution from a least-squares slope); unchanged when shorter than one period."""
    if period is None or len(t) < 3 or t[-1] - t[0] < period:
        return np.ones(len(t), dtype=bool)
    n = int((t[-1] - t[0]) // period)
    return t <= t[0] + n * period + 1e-9


def deck_period(cfg: dict[str, Any]) -> float | None:
    freqs = [term["frequency_hz"] for term in cfg["deck"]["vertical"]
             if term["amplitude"] > 0 and term["frequency_hz"] > 0]
    return 1.0 / min(freqs) if freqs else None


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True, default=float))


def pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
