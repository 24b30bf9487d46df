"""The services' typed config is the schema's: one source of defaults (rig/config_schema.py)."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest

import rig.config
from protocol.config_keys import Key
from protocol.schema_fields import from_config, schema_field, schema_fields
from rig.config_schema import SCHEMA
from rig.runtime.validation import Limits, limits_from_config
from services.camera_renderer.config import CameraConfig
from services.controller.config import ControllerConfig
from services.controller.node import controller_config
from services.flow_estimator.estimator import EstimatorConfig
from services.moving_deck.config import DeckConfig
from services.moving_deck.motion import Term, VelocitySegment
from services.vehicle_plant.disturbance import DisturbanceParams
from services.vehicle_plant.imu import ImuParams
from services.vehicle_plant.node import disturbance_params, imu_params, plant_params
from services.vehicle_plant.params import PlantParams
from services.wind_gust.gust import GustParams

SECTIONS = [ControllerConfig, PlantParams, DisturbanceParams, ImuParams, Limits, EstimatorConfig, GustParams,
            CameraConfig, DeckConfig]

# Controller keys the node resolves into run-time fields rather than copying them.
RUNTIME_KEYS = {"controller.landing.delay_margin", "controller.position.h0"}


def schema_key_spec(dotted: str) -> Key:
    node: Any = SCHEMA
    for part in dotted.split("."):
        node = node[part]
    assert isinstance(node, Key), dotted
    return node


def leaf_keys(schema: dict[str, Any], prefix: str) -> set[str]:
    out: set[str] = set()
    for name, spec in schema.items():
        out |= leaf_keys(spec, f"{prefix}{name}.") if isinstance(spec, dict) else {prefix + name}
    return out


def attribute(obj: Any, path: str) -> Any:
    for name in path.split("."):
        obj = getattr(obj, name)
    return obj


def diverging_defaults(cls: type[Any]) -> list[str]:
    """Fields whose default is not the schema's default, both as the dataclass holds them (a vec3
    list made a tuple, a deck motion table made a Term: its conversion applied to both)."""
    schema, default = from_config(cls, rig.config.defaults()), cls()
    return [f"{path}: {attribute(default, path)!r} != schema {key} = {attribute(schema, path)!r}"
            for path, (key, _) in schema_fields(cls).items() if attribute(schema, path) != attribute(default, path)]


def test_the_controller_built_from_defaults_is_the_one_rig_up_runs() -> None:
    ran = controller_config(rig.config.defaults())  # what the controller node builds under `rig up`
    built = ControllerConfig()
    for f in dataclasses.fields(ControllerConfig):
        assert getattr(ran, f.name) == getattr(built, f.name), f.name
    assert ran == built


def test_the_plant_built_from_defaults_is_the_one_rig_up_runs() -> None:
    cfg = rig.config.defaults()
    assert plant_params(cfg) == PlantParams()
    assert disturbance_params(cfg) == DisturbanceParams(seed=cfg["run"]["seed"])
    assert imu_params(cfg) == ImuParams(seed=cfg["run"]["seed"] + 7)
    assert limits_from_config(cfg) == Limits()
    assert from_config(EstimatorConfig, cfg) == EstimatorConfig()
    assert from_config(GustParams, cfg) == GustParams()
    assert from_config(CameraConfig, cfg) == CameraConfig()
    assert from_config(DeckConfig, cfg) == DeckConfig()


@pytest.mark.parametrize("cls", SECTIONS, ids=lambda c: c.__name__)
def test_every_schema_field_default_is_the_schemas(cls: type[Any]) -> None:
    assert schema_fields(cls)
    assert diverging_defaults(cls) == []


def test_a_diverging_default_is_caught() -> None:
    @dataclasses.dataclass(frozen=True)
    class Diverged:
        kp: float = schema_field("controller.hover", 99.0)

    assert diverging_defaults(Diverged) == ["kp: 99.0 != schema controller.hover.kp = 3.0"]


def test_every_controller_key_reaches_the_controller() -> None:
    used = {key for key, _ in schema_fields(ControllerConfig).values()}
    assert leaf_keys(SCHEMA["controller"], "controller.") - used == RUNTIME_KEYS
    assert {"vehicle.mass", "vehicle.gravity"} <= used


def test_a_set_key_reaches_its_field() -> None:
    cfg = rig.config.load(sets=["controller.abort.omega=0.7", "controller.failsafe.gate=0.9",
                                "controller.estimator.bias_gain=0.05", "controller.oscillation.trigger_final=true",
                                "controller.limits.max_tilt_deg=20", "vehicle.mass=1.2"])
    c = controller_config(cfg)
    assert (c.abort_omega, c.gate.gate, c.velocity.bias_gain, c.oscillation_trigger_final, c.mass) == (
        0.7, 0.9, 0.05, True, 1.2)
    assert c.limits.max_tilt == pytest.approx(0.349066, abs=1e-6)
    cfg = rig.config.load(sets=["vehicle.attitude_zeta=0.7", "vehicle.gust_tau=0.02", "vehicle.imu.accel_noise=0.1",
                                "vehicle.disturbance=[0.0, 0.1, -0.9]"])
    assert plant_params(cfg).attitude_zeta == 0.7
    dist = disturbance_params(cfg)
    assert (dist.gust_tau, dist.gust_sample_period, dist.disturbance) == (0.02, 0.004, (0.0, 0.1, -0.9))
    assert imu_params(cfg).accel_noise == (0.1, 0.1, 0.1)


def test_run_time_fields_are_checked() -> None:
    with pytest.raises(TypeError, match="kq"):
        from_config(ControllerConfig, rig.config.defaults(), kq=1.0)


def test_a_renamed_or_converted_field_takes_its_key() -> None:
    cfg = rig.config.load(sets=["camera.blur_sigma=0.5", "run.seed=4", "deck.z0=0.2",
                                'deck.lateral=[{axis="y", velocity=0.2, start=1.0, stop=3.0, ramp=0.5}, '
                                '{axis="x", amplitude=0.3, frequency_hz=0.1}]'])
    camera = from_config(CameraConfig, cfg)
    assert (camera.blur_sigma_px, camera.seed) == (0.5, 4)
    assert camera.renderer().blur_sigma_px == 0.5
    deck = from_config(DeckConfig, cfg)
    assert deck.lateral == (("y", VelocitySegment(velocity=0.2, start=1.0, stop=3.0, ramp=0.5)),
                            ("x", Term(amplitude=0.3, frequency_hz=0.1, phase=0.0, start=0.0)))
    motion = deck.motion()
    assert (motion.origin, motion.vertical) == ((0.0, 0.0, 0.2), DeckConfig().vertical)
    assert [len(motion.lateral_x), len(motion.lateral_y)] == [1, 1]
