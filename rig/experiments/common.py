"""Shared pieces of the experiments: configs, windows, figures."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rig.config import load


def experiment_config(base_sets: list[str], user_sets: list[str], clock: str) -> dict[str, Any]:
    cfg = load(None, [*base_sets, *user_sets])
    cfg["run"]["clock"] = clock
    return cfg


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True, default=float))


def pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
