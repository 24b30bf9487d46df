"""ros2/rig_msgs, the ROS 2 interface package of the rig's own types: the same .msg files as
protocol/msg/rig_msgs, every one in CMakeLists.txt's rosidl_generate_interfaces, every package they use
declared in package.xml, each file accepted by rosidl's own .msg parser, and rosidl's own pipeline
(Jazzy's rosidl_adapter .msg -> .idl, rosidl_generator_type_description, the first steps of a colcon
build) giving every protocol/msg type the RIHS01 hash protocol.ros2_names computes with rosbags."""

from __future__ import annotations

import json
import re
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from rosidl_adapter.msg import convert_msg_to_idl
from rosidl_adapter.parser import BaseType, parse_message_string, validate_field_types
from rosidl_generator_type_description import generate_type_hash

from protocol import ros2_names
from protocol.definitions import MSG_DIR, all_types, parse_msg, registry
from tests.conftest import ROOT

PACKAGE = ROOT / "ros2" / "rig_msgs"
PACKAGE_MSGS = PACKAGE / "msg"
PROTOCOL_MSGS = MSG_DIR / "rig_msgs"


def msg_files(folder: Path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in sorted(folder.glob("*.msg"))}


def rosidl_specs() -> dict[str, Any]:
    return {f.stem: parse_message_string("rig_msgs", f.stem, f.read_text(encoding="utf-8"))
            for f in sorted(PACKAGE_MSGS.glob("*.msg"))}


def used_packages() -> set[str]:
    """The packages whose types the definitions' fields use, other than rig_msgs itself."""
    packages = set()
    for spec in rosidl_specs().values():
        for field in spec.fields:
            if not field.type.is_primitive_type():
                packages.add(field.type.pkg_name)
    return packages - {"rig_msgs"}


def test_the_package_holds_the_protocol_definitions() -> None:
    package, protocol = msg_files(PACKAGE_MSGS), msg_files(PROTOCOL_MSGS)
    assert protocol, "no protocol/msg/rig_msgs definitions"
    assert sorted(package) == sorted(protocol)
    different = [name for name in protocol if package[name] != protocol[name]]
    assert not different, f"ros2/rig_msgs/msg differs from protocol/msg/rig_msgs in {different}; copy them over"


def test_rosidl_parses_every_definition() -> None:
    specs = rosidl_specs()
    known = [BaseType(t.replace("/msg/", "/")) for t in all_types()]
    for name, spec in specs.items():
        validate_field_types(spec, known)  # raises on a type no package of the tree defines
        ours = parse_msg((PACKAGE_MSGS / f"{name}.msg").read_text(encoding="utf-8"), f"rig_msgs/{name}")
        assert [f.name for f in spec.fields] == [f.name for f in ours.fields]
        assert [c.name for c in spec.constants] == [c.name for c in ours.constants]


def test_cmakelists_generates_every_definition() -> None:
    text = (PACKAGE / "CMakeLists.txt").read_text(encoding="utf-8")
    assert re.search(r"^project\(rig_msgs\)$", text, re.MULTILINE)
    block = re.search(r"rosidl_generate_interfaces\(\$\{PROJECT_NAME\}(.*?)\)", text, re.DOTALL)
    assert block, "no rosidl_generate_interfaces(${PROJECT_NAME} ...)"
    body, _, deps = block[1].partition("DEPENDENCIES")
    listed = re.findall(r'"([^"]+)"', body)
    assert len(listed) == len(set(listed))
    assert sorted(listed) == sorted(f"msg/{name}" for name in msg_files(PACKAGE_MSGS))
    assert set(deps.split()) == used_packages()
    found = set(re.findall(r"find_package\((\w+) REQUIRED\)", text))
    assert {"ament_cmake", "rosidl_default_generators"} | used_packages() <= found


def test_package_xml_declares_what_the_definitions_use() -> None:
    root = ET.parse(PACKAGE / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "rig_msgs"

    def texts(tag: str) -> set[str]:
        return {str(e.text).strip() for e in root.findall(tag)}

    depends = texts("depend") | (texts("build_depend") & texts("exec_depend"))
    assert depends == used_packages() == {"builtin_interfaces", "geometry_msgs", "std_msgs"}
    assert {"ament_cmake", "rosidl_default_generators"} <= texts("buildtool_depend")
    assert "rosidl_default_runtime" in texts("exec_depend")
    assert texts("member_of_group") == {"rosidl_interface_packages"}
    assert root.findtext("export/build_type") == "ament_cmake"
    assert root.findtext("license") and root.find("maintainer") is not None and root.findtext("version")


def rosidl_hashes(work: Path) -> dict[str, str]:
    """RIHS01 hash of every protocol/msg type as a colcon build of the packages would generate it."""
    packages: dict[str, set[str]] = {name.split("/")[0]: set() for name in registry()}
    for name, mdef in registry().items():
        packages[name.split("/")[0]] |= {d.split("/")[0] for d in mdef.dependencies} - {name.split("/")[0]}
    done: list[str] = []
    hashes: dict[str, str] = {}
    while len(done) < len(packages):  # each package after the ones it uses, as colcon orders them
        pkg = next(p for p in sorted(packages) if p not in done and packages[p] <= set(done))
        src, idl, out = work / "src" / pkg, work / "idl" / pkg, work / "json" / pkg
        (src / "msg").mkdir(parents=True)
        tuples = []
        for file in sorted((MSG_DIR / pkg).glob("*.msg")):
            shutil.copy(file, src / "msg" / file.name)
            convert_msg_to_idl(src, pkg, Path("msg") / file.name, idl / "msg")
            tuples.append(f"{idl}:msg/{file.stem}.idl")
        args = work / f"{pkg}.json"
        args.write_text(json.dumps({"package_name": pkg, "output_dir": str(out), "idl_tuples": tuples,
                                    "include_paths": [f"{p}:{work / 'json' / p}" for p in done]}))
        for path in generate_type_hash(str(args)):
            generated = json.loads(Path(path).read_text(encoding="utf-8"))
            top = generated["type_hashes"][0]
            hashes[top["type_name"]] = top["hash_string"]
        done.append(pkg)
    return hashes


def test_rosidl_generates_the_hashes_of_protocol_ros2_names(tmp_path: Path) -> None:
    generated = rosidl_hashes(tmp_path)
    assert set(generated) == set(registry())
    assert generated == dict(ros2_names.type_hashes())
