"""Where each service's node module lives. A node module exposes `setup(node)`."""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable
from typing import Any

from protocol.service_api import ServiceNode

MODULES: dict[str, str] = {
    "moving-deck": "services.moving_deck.node",
    "vehicle-plant": "services.vehicle_plant.node",
    "camera-renderer": "services.camera_renderer.node",
    "flow-estimator": "services.flow_estimator.node",
    "controller": "services.controller.node",
    "ground-station": "services.ground_station.node",
    "recorder": "rig.recorder",
    "replay": "rig.replay",
}


def setup_function(name: str) -> Callable[[ServiceNode], object]:
    """The service's `setup(node)` (node: what protocol.service_api.ServiceNode names)."""
    try:
        module = importlib.import_module(MODULES[name])
    except KeyError:
        raise KeyError(f"unknown service {name!r}; known: {', '.join(MODULES)}") from None
    setup: Callable[[ServiceNode], object] = module.setup
    return setup


def needed(cfg: dict[str, Any], name: str) -> bool:
    """Whether the rig starts this service (enabled, and useful in this configuration)."""
    if not cfg["services"][name]["enabled"]:
        return False
    if name == "camera-renderer" and cfg["flow"]["mode"] == "oracle":
        return False
    if name == "replay" and not cfg["replay"]["file"]:
        return False  # only `rig replay` configures it
    return importlib.util.find_spec(MODULES[name].rsplit(".", 1)[0]) is not None
