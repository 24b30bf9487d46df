"""Configuration: defaults, --set overrides, errors that name the key, generated docs current."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from rig.config import ConfigError, load, parse_value
from rig.tools.docs import config_md, protocol_md
from tests.conftest import ROOT, rig_cmd, rig_env


def test_defaults_are_the_papers_vehicle() -> None:
    cfg = load()
    assert cfg["vehicle"]["mass"] == 0.85
    assert cfg["camera"]["fov_deg"] == 30.0
    assert cfg["controller"]["rate_hz"] == 15.0
    assert cfg["zenoh"]["endpoint"] == "tcp/127.0.0.1:7447"


def test_set_takes_toml_values() -> None:
    cfg = load(None, ["vehicle.mass=1.2", "flow.mode=vision", 'deck.vertical=[{amplitude=0.2, frequency_hz=0.1}]',
                      "vehicle.disturbance=[0, 0.5, -1]"])
    assert cfg["vehicle"]["mass"] == 1.2 and cfg["flow"]["mode"] == "vision"
    assert cfg["deck"]["vertical"][0]["amplitude"] == 0.2 and cfg["deck"]["vertical"][0]["phase"] == 0.0
    assert cfg["vehicle"]["disturbance"] == [0.0, 0.5, -1.0]
    assert parse_value("[1, 2]") == [1, 2] and parse_value("abc") == "abc"


@pytest.mark.parametrize("item, key", [
    ("vehicle.mas=1", "vehicle.mas"),
    ("vehicle.mass=-1", "vehicle.mass"),
    ("vehicle.mass=\"heavy\"", "vehicle.mass"),
    ("flow.mode=laser", "flow.mode"),
    ("deck.vertical=[{amplitud=1}]", "deck.vertical[0].amplitud"),
    ("links=[{topic=\"rig/flow\", subscriber=\"nobody\"}]", "links[0].subscriber"),
    ("services.controller.restart=sometimes", "services.controller.restart"),
    ("vehicle.disturbance=[1, 2]", "vehicle.disturbance"),
])
def test_bad_values_fail_naming_the_key(item: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        load(None, [item])


def test_bad_config_file_fails_at_load(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[vehicle]\nmass = 0.85\n[controller.hover]\nkpp = 3\n")
    res = subprocess.run(rig_cmd("up", str(p), "--out", str(tmp_path / "o")), capture_output=True, text=True,
                         env=rig_env(), cwd=ROOT, timeout=60)
    assert res.returncode == 2
    assert "controller.hover.kpp" in res.stderr and "did you mean 'kp'" in res.stderr


def test_docs_are_generated_from_the_code() -> None:
    assert (ROOT / "docs" / "config.md").read_text() == config_md(), "run `rig docs`"
    assert (ROOT / "docs" / "protocol.md").read_text() == protocol_md(), "run `rig docs`"


def test_every_key_is_documented() -> None:
    text = config_md()
    def walk(d: dict, prefix: str = "") -> list[str]:
        out = []
        for k, v in d.items():
            if isinstance(v, dict) and k != "services":
                out += walk(v, f"{prefix}{k}.")
            else:
                out.append(f"{prefix}{k}")
        return out
    for key in walk(load()):
        if key.startswith(("links", "deck.vertical", "deck.lateral", "services")):
            continue
        assert f"`{key}`" in text, key
