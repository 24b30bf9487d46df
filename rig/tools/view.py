"""`rig view`: open a recording in Rerun (the ground station's ground.rrd, or an MCAP converted)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from mcap.reader import make_reader


def rerun_executable() -> str:
    beside = Path(sys.executable).with_name("rerun")  # the venv's rerun CLI (rerun-sdk ships it)
    if beside.exists():
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the rerun CLI is not installed (pip install rerun-sdk)")
    return found


def _lockstep(mcap: Path) -> bool:
    with open(mcap, "rb") as f:
        for meta in make_reader(f).iter_metadata():
            if meta.name == "run":
                return meta.metadata.get("clock") == "lockstep"
            if meta.name == "config":
                return json.loads(meta.metadata["json"])["run"]["clock"] == "lockstep"
    return False


def convert(mcap: Path, rrd: Path | None = None) -> Path:
    """`rerun mcap convert`; lockstep recordings (sim time from 0) get duration timelines."""
    rrd = rrd or mcap.with_suffix(".rrd")
    cmd = [rerun_executable(), "mcap", "convert", str(mcap), "-o", str(rrd)]
    if _lockstep(mcap):
        cmd += ["--timeline-type", "duration"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"rerun mcap convert failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return rrd


def resolve(path: Path) -> Path:
    """The .rrd to open: RUN_DIR/ground.rrd, else RUN_DIR/rig.mcap converted; an .mcap converted."""
    if path.is_dir():
        if (path / "ground.rrd").exists():
            return path / "ground.rrd"
        if (path / "rig.mcap").exists():
            return convert(path / "rig.mcap")
        raise FileNotFoundError(f"{path}: neither ground.rrd nor rig.mcap")
    if not path.exists():
        raise FileNotFoundError(path)
    if path.suffix == ".mcap":
        return convert(path)
    return path


def view(path: Path, *, spawn: bool = True) -> int:
    try:
        rrd = resolve(path)
    except (FileNotFoundError, RuntimeError) as exc:
        print(f"rig view: {exc}", file=sys.stderr)
        return 2
    print(rrd, flush=True)
    if not spawn:
        return 0
    return subprocess.call([rerun_executable(), str(rrd)])
