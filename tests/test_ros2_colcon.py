"""ros2/rig_msgs built by `colcon build` against ROS 2's own packages (Kilted, as PyPI's ros-* wheels
in the venv `make ros2-env` makes), and the payloads of a rig recording decoded by rclpy's own
deserializer (rmw_fastrtps) into the generated classes (rig_msgs/OpticalFlow, sensor_msgs/Image,
nav_msgs/Odometry, ...): every field equal to protocol.codec's decoding, and rclpy's serialization of
the decoded message decoded back by protocol.codec to the same message.

The ROS venv is $RIG_ROS2_ENV (make test sets it), else .ros2env; a missing venv fails the tests
(they never skip: `make ros2-env` makes it). The build is cached in that venv under the hash of the package's
definitions and ros2/requirements.txt: a changed definition is built again (about a minute of CPU on
an idle machine) before the payloads are decoded with it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from protocol import codec, ros2_names
from tests.conftest import ROOT, run_rig
from tests.ros2_build import PACKAGE, build, ros_environ

DECODER = ROOT / "tests" / "ros2_decode.py"
ENV_VAR = "RIG_ROS2_ENV"

pytestmark = pytest.mark.timeout(1800)  # the first build: ~75 s of CPU, minutes on a shared machine


@pytest.fixture(scope="module")
def ros2_env() -> Path:
    named = os.environ.get(ENV_VAR)
    env = ROOT / (named or ".ros2env")
    if not (env / ".installed").is_file():
        pytest.fail(f"no ROS 2 venv at {env}: run `make ros2-env` (make test makes it)")
    return env


@pytest.fixture(scope="module")
def install(ros2_env: Path) -> Path:
    """The install prefix of rig_msgs, as `colcon build` in a workspace holding ros2/rig_msgs makes it
    (tests/ros2_build.py: made by `make ros2-env`, built here when a definition changed)."""
    try:
        return build(ros2_env)
    except RuntimeError as exc:
        pytest.fail(str(exc))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, str]]:
    """The first, middle and last payload of every topic of a one-second lockstep `rig up` recording."""
    out = tmp_path_factory.mktemp("ros2-colcon") / "run"
    proc = run_rig(out, "--duration", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    by_topic: dict[str, list[tuple[str, bytes]]] = {}
    with open(out / "rig.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None and channel.message_encoding == "cdr"
            # the ROS 2 name (/rig/flow) whether the recording names its channels with the slash or not
            by_topic.setdefault("/" + channel.topic.lstrip("/"), []).append((schema.name, message.data))
    return [{"topic": topic, "type": msgs[i][0], "cdr": msgs[i][1].hex()}
            for topic, msgs in sorted(by_topic.items()) for i in sorted({0, len(msgs) // 2, len(msgs) - 1})]


def truncated_flow(recorded: list[dict[str, str]]) -> dict[str, str]:
    flow = next(r for r in recorded if r["topic"] == "/rig/flow")
    return flow | {"cdr": flow["cdr"][: len(flow["cdr"]) // 4 * 2]}  # half of its bytes


def rclpy_decode(env: Path, install: Path, requests: list[dict[str, str]]) -> list[dict[str, Any]]:
    (site,) = install.glob("lib/python3*/site-packages")
    proc = subprocess.run(
        [str(env / "bin" / "python"), str(DECODER)], input=json.dumps(requests), capture_output=True, text=True,
        timeout=120, env=ros_environ(env, PYTHONPATH=str(site), LD_LIBRARY_PATH=str(install / "lib"),
                                     AMENT_PREFIX_PATH=f"{install}:{env}"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    decoded: list[dict[str, Any]] = json.loads(proc.stdout)
    assert len(decoded) == len(requests)
    return decoded


@pytest.fixture(scope="module")
def decoded(ros2_env: Path, install: Path, recorded: list[dict[str, str]]) -> list[dict[str, Any]]:
    """rclpy's answer for every recorded payload, then for a truncated rig/flow payload (last)."""
    return rclpy_decode(ros2_env, install, [*recorded, truncated_flow(recorded)])


def plain(value: Any) -> Any:
    """A protocol message as tests/ros2_decode.py prints a ROS one: field name -> value, bytes as hex."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value).hex()
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def same(a: Any, b: Any) -> bool:
    """Equal as JSON text: a NaN field (a controller status before the first flow) equals a NaN."""
    return json.dumps(a) == json.dumps(b)


def test_colcon_builds_the_types_the_rig_advertises(ros2_env: Path, install: Path) -> None:
    """Every definition built, with the RIHS01 hash rosidl generated equal to the one the rig puts in its
    topic keys; the ROS packages' own types (from the wheels) likewise."""
    advertised = dict(ros2_names.type_hashes())
    names = sorted(f.stem for f in (PACKAGE / "msg").glob("*.msg"))
    assert (install / "share" / "rig_msgs" / "package.xml").is_file()
    for name in names:
        assert list(install.glob(f"lib/python3*/site-packages/rig_msgs/msg/_{_snake(name)}.py")), name
    built: dict[str, str] = {}
    for prefix in (install, ros2_env):
        for path in prefix.glob("share/*/msg/*.json"):
            top = json.loads(path.read_text(encoding="utf-8"))["type_hashes"][0]
            if top["type_name"] in advertised:
                built.setdefault(top["type_name"], top["hash_string"])
    assert {f"rig_msgs/msg/{n}" for n in names} <= set(built)
    assert built == advertised


def _snake(name: str) -> str:
    return "".join(f"_{c.lower()}" if c.isupper() and i else c.lower() for i, c in enumerate(name))


def test_rclpy_decodes_every_recorded_topic_as_the_rig_does(
        recorded: list[dict[str, str]], decoded: list[dict[str, Any]]) -> None:
    types = {r["topic"]: r["type"] for r in recorded}
    assert types["/rig/flow"] == "rig_msgs/msg/OpticalFlow"
    assert types["/rig/camera/image"] == "sensor_msgs/msg/Image"
    assert types["/rig/vehicle/odom"] == "nav_msgs/msg/Odometry"
    for request, answer in zip(recorded, decoded[:-1], strict=True):
        assert "error" not in answer, (request["topic"], answer)
        ours = plain(codec.decode(request["type"], bytes.fromhex(request["cdr"])))
        assert same(answer["message"], ours), (request["topic"], answer["message"], ours)
    flows = [a["message"] for r, a in zip(recorded, decoded[:-1], strict=True) if r["topic"] == "/rig/flow"]
    assert any(f["n_points"] > 0 and f["w"]["z"] != 0.0 for f in flows)  # real fits, not default messages


def test_the_rig_decodes_what_rclpy_serializes(recorded: list[dict[str, str]], decoded: list[dict[str, Any]]) -> None:
    """Fast CDR leaves alignment padding unwritten (the rig writes zeros), so the bytes are compared by
    length and by what they decode to."""
    for request, answer in zip(recorded, decoded[:-1], strict=True):
        assert "cdr" in answer, (request["topic"], answer)
        ours, theirs = bytes.fromhex(request["cdr"]), bytes.fromhex(answer["cdr"])
        assert len(theirs) == len(ours), request["topic"]
        assert same(plain(codec.decode(request["type"], theirs)), plain(codec.decode(request["type"], ours)))


def test_rclpy_rejects_a_payload_its_definition_does_not_fit(decoded: list[dict[str, Any]]) -> None:
    assert "deserialize" in decoded[-1].get("error", ""), decoded[-1]
