"""The controller the law and phase tests drive: the one `rig up` builds with the Fig 1 preset."""

from __future__ import annotations

import dataclasses
from typing import Any

import rig.config
from rig.presets import FIG1_CONTROLLER, as_sets
from services.controller.config import ControllerConfig
from services.controller.gain_condition import FIG1_DECK_ACCEL
from services.controller.node import controller_config

# Started by hand (no autostart, no scheduled landing), the Fig 1 deck's bound known from the first
# step, no flow-age limit (the tests stamp flow at will).
BENCH: dict[str, Any] = {"autostart": False, "land_at": None, "deck_accel_bound": FIG1_DECK_ACCEL, "max_age": 0.0}


def bench_config(**fields: Any) -> ControllerConfig:
    base = controller_config(rig.config.load(sets=as_sets(FIG1_CONTROLLER)))
    return dataclasses.replace(base, **{**BENCH, **fields})
