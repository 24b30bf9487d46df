"""Hardware adapters: real devices in place of simulated services (`rig adapter KIND`).

An adapter is a real-time rig node in its own process: it takes the same CONFIG and `--set`
options as `rig up`, joins the running rig at zenoh.endpoint (with services.NAME.zenoh_config or
zenoh.config for deployments), and publishes the topics of the service it replaces with the stamps
and frames of the contract (docs/hardware.md).

- camera  (rig.adapters.camera):  OpenCV VideoCapture -> rig/camera/image + rig/camera/info
- mavlink (rig.adapters.mavlink): flight controller and flow sensor over MAVLink <-> rig/vehicle/imu,
  rig/flow, rig/vehicle/contact, rig/control/thrust
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable
from typing import Any

ADAPTERS = {"camera": "rig.adapters.camera", "mavlink": "rig.adapters.mavlink"}


def add_adapter_parsers(sub: Any, add_config_args: Callable[[argparse.ArgumentParser], None],
                        func: Callable[[argparse.Namespace], int]) -> None:
    ad = sub.add_parser("adapter", help="join a running rig with real hardware in place of a simulated service "
                        "(camera, mavlink); takes the CONFIG and --set options of `rig up`")
    kinds = ad.add_subparsers(dest="kind", required=True)

    cam = kinds.add_parser("camera", help="a camera (device, video file or GStreamer pipeline) in place of "
                           "camera-renderer: rig/camera/image (mono8) and rig/camera/info")
    add_config_args(cam)
    cam.add_argument("--source", required=True, metavar="DEVICE_INDEX|VIDEO_FILE|GSTREAMER_PIPELINE|URL")
    cam.add_argument("--rate", type=float, default=0.0, metavar="HZ",
                     help="publish at most this many frames per second (default: every frame)")
    cam.add_argument("--calibration", metavar="FILE", help="intrinsics: JSON {K, D, width, height}, ROS "
                     "camera_info YAML or OpenCV FileStorage YAML (default: camera.* of the config)")
    cam.add_argument("--loop", action="store_true", help="video file: restart at the end instead of exiting")
    cam.add_argument("--name", default="camera-adapter", help="node name (liveliness, parameters)")
    cam.set_defaults(func=func)

    mav = kinds.add_parser("mavlink", help="a flight controller and optical-flow sensor over MAVLink in place of "
                           "vehicle-plant and flow-estimator (offboard SET_ATTITUDE_TARGET from rig/control/thrust)")
    add_config_args(mav)
    mav.add_argument("--connect", metavar="URL", help="mavutil connection: udpin:0.0.0.0:14540, "
                     "udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyACM0,921600 (default: mavlink.connect)")
    mav.add_argument("--name", default="mavlink-adapter", help="node name (liveliness, parameters)")
    mav.set_defaults(func=func)


def run_adapter(args: argparse.Namespace, cfg: dict[str, Any]) -> int:
    module = importlib.import_module(ADAPTERS[args.kind])
    return int(module.main(args, cfg))
