"""`colcon build` of ros2/rig_msgs in the ROS 2 venv (`make ros2-env`), cached in that venv under the hash
of what the build depends on. `make ros2-env` builds it once (`python -m tests.ros2_build .ros2env`), so
that the test suite only checks it; tests/test_ros2_colcon.py builds it again when a definition changed.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "ros2" / "rig_msgs"
REQUIREMENTS = ROOT / "ros2" / "requirements.txt"


def build_key() -> str:
    """Hash of what the build depends on: the package's definitions and build files, the ROS wheels."""
    digest = hashlib.sha256()
    files = [*sorted((PACKAGE / "msg").glob("*.msg")), PACKAGE / "package.xml", PACKAGE / "CMakeLists.txt"]
    files.append(REQUIREMENTS)
    for path in files:
        digest.update(f"{path.relative_to(ROOT)}\0".encode() + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def ros_environ(env: Path, **extra: str) -> dict[str, str]:
    """This process's environment without the project venv's Python settings, with the ROS venv first."""
    environ = {k: v for k, v in os.environ.items()
               if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME", "_ROS_WHEELS_BOOTSTRAP_COMPLETE")}
    environ["PATH"] = f"{env / 'bin'}:{environ.get('PATH', '/usr/bin:/bin')}"
    return environ | extra


def build(ros2_env: Path) -> Path:
    """The install prefix of rig_msgs, as `colcon build` in a workspace holding ros2/rig_msgs makes it;
    raises RuntimeError with colcon's output when the build fails."""
    cache = ros2_env / "rig_msgs-builds" / build_key()
    prefix = cache / "install" / "rig_msgs"
    if prefix.is_dir():
        return prefix
    work = ros2_env / "rig_msgs-builds" / f"work-{uuid.uuid4().hex[:8]}"
    try:
        shutil.copytree(PACKAGE, work / "src" / "rig_msgs")
        python = ros2_env / "bin" / "python3"
        proc = subprocess.run(
            [str(ros2_env / "bin" / "colcon"), "build", "--cmake-args", f"-DPython3_EXECUTABLE={python}"],
            cwd=work, capture_output=True, text=True, timeout=1800,
            env=ros_environ(ros2_env, AMENT_PREFIX_PATH=str(ros2_env), CMAKE_PREFIX_PATH=str(ros2_env)))
        logs = sorted(work.glob("log/latest_build/rig_msgs/std*.log"))
        log = "".join(p.read_text(errors="replace") for p in logs)
        if proc.returncode != 0:
            raise RuntimeError(f"colcon build:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}\n{log[-4000:]}")
        cache.mkdir(parents=True, exist_ok=True)
        (work / "install").rename(cache / "install")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return prefix


if __name__ == "__main__":
    print(f"rig_msgs built: {build(Path(sys.argv[1]).resolve())}")
