"""Point the ROS 2 wheels' exported CMake targets at this venv's Python headers.

The ros-*-msgs wheels were built in a manylinux image: their *__rosidl_generator_pyExport.cmake files
name that image's Python include directory (/opt/python/cp3X-cp3X/include/python3.X) and its numpy
headers, which do not exist elsewhere, and CMake refuses to generate a build that links an imported
target with a missing include directory (`colcon build` of any interface package depending on them
fails). Run with the venv's python after installing the wheels; rewriting is idempotent.
"""

from __future__ import annotations

import re
import sys
import sysconfig
from pathlib import Path

import numpy as np

BUILD_PREFIX = r"/opt/python/cp3\d+-cp3\d+t?"
PY_INCLUDE = re.compile(BUILD_PREFIX + r"/include/python3\.\d+t?")
NUMPY_INCLUDE = re.compile(BUILD_PREFIX + r"/lib/python3\.\d+t?/site-packages/numpy/_core/include")


def fix(share: Path) -> list[Path]:
    fixed = []
    for path in sorted(share.glob("*/cmake/*Export.cmake")):
        text = path.read_text(encoding="utf-8")
        new = NUMPY_INCLUDE.sub(np.get_include(), text)
        new = PY_INCLUDE.sub(sysconfig.get_paths()["include"], new)
        if new != text:
            path.write_text(new, encoding="utf-8")
            fixed.append(path)
    return fixed


if __name__ == "__main__":
    fixed = fix(Path(sys.prefix) / "share")
    print(f"{len(fixed)} exported CMake target files pointed at {sysconfig.get_paths()['include']}")
