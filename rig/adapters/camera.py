"""`rig adapter camera`: a real camera (or a video file) in place of camera-renderer.

Publishes, for every frame passed by --rate, rig/camera/info then rig/camera/image with the same
header stamp (the capture time, see rig.adapters.camera_source), frame_id camera_optical, mono8 at
camera.width x camera.height (resized when the source differs; the intrinsics are scaled with it).
The intrinsics come from --calibration, else from camera.* of the config (camera.fov_deg).
"""

from __future__ import annotations

import argparse
from typing import Any

from protocol import frames
from protocol import messages as m
from protocol.interface import Output, ServiceInterface
from protocol.stamps import to_time
from protocol.topics import CAMERA_IMAGE, CAMERA_INFO
from rig.adapters.base import AdapterContext, run_node
from rig.adapters.camera_source import (
    Calibration,
    Frame,
    FrameSource,
    RateLimit,
    calibration_from_config,
    fit_size,
    load_calibration,
    to_mono,
)


def camera_info(calib: Calibration, stamp_ns: int) -> Any:
    f = calib.info_fields()
    return m.CameraInfo(header=m.Header(stamp=to_time(stamp_ns), frame_id=frames.CAMERA), height=f["height"],
                        width=f["width"], distortion_model=f["distortion_model"], d=f["d"], k=f["k"], r=f["r"],
                        p=f["p"])


def image(img: Any, stamp_ns: int) -> Any:
    return m.Image(header=m.Header(stamp=to_time(stamp_ns), frame_id=frames.CAMERA), height=img.shape[0],
                   width=img.shape[1], encoding="mono8", is_bigendian=0, step=img.shape[1], data=img.tobytes())


# What the adapter speaks: camera-renderer's outputs (it stands in for it), nothing else.
INTERFACE = ServiceInterface(
    name="camera-adapter", node="rig.adapters.camera",
    summary="A camera device, video file or image folder in place of camera-renderer.",
    outputs=(Output(CAMERA_INFO), Output(CAMERA_IMAGE)))


def main(args: argparse.Namespace, cfg: dict[str, Any]) -> int:
    calib = load_calibration(args.calibration) if args.calibration else calibration_from_config(cfg)
    width, height = int(cfg["camera"]["width"]), int(cfg["camera"]["height"])

    def setup(node: Any, ctx: AdapterContext) -> None:
        info_pub = node.publisher(CAMERA_INFO)
        image_pub = node.publisher(CAMERA_IMAGE)
        limit = RateLimit(float(args.rate or 0.0))
        stats = {"frames": 0, "skipped": 0, "source": args.source}
        scaled: dict[tuple[int, int], Calibration] = {}

        def on_event(code: str, text: str) -> None:
            node.call_soon(lambda: node.event(code, text, level=30 if code in ("camera.lost",
                                                                                 "camera.reopen_failed") else 20))

        source = FrameSource(args.source, loop=args.loop, on_event=on_event)

        def publish(frame: Frame) -> None:
            mono = to_mono(frame.image)
            native = (mono.shape[1], mono.shape[0])
            if native not in scaled:  # the calibration is for the sensor's native size
                base = calib if (calib.width, calib.height) == native else calib.scaled(*native)
                scaled[native] = base.scaled(width, height)
            img = fit_size(mono, width, height)
            info_pub.publish(camera_info(scaled[native], frame.stamp_ns))
            image_pub.publish(image(img, frame.stamp_ns))
            stats["frames"] += 1

        def capture() -> None:
            # Do not publish before the rig's subscribers are known: the first frames would be lost.
            for key in (CAMERA_INFO, CAMERA_IMAGE):
                if hasattr(node.bus, "wait_matching") and not node.bus.wait_matching(key, 10.0):
                    on_event("camera.no_subscriber", f"no subscriber for {key} after 10 s: publishing anyway")
            for frame in source.frames(ctx.stop):
                if not limit.accept(frame.stamp_ns):
                    stats["skipped"] += 1
                    continue
                node.call_soon(lambda f=frame: publish(f))
            # Queued frames are published first: the executor runs actions in time order.
            node.call_soon(lambda: ctx.finish(0, f"{args.source}: {source.frames_read} frames read, "
                                              f"{stats['frames']} published"))

        ctx.thread(capture, "capture")
        node.on_params(lambda: {**stats, "kind": source.kind, "reconnects": source.reconnects,
                                "width": width, "height": height})

    return run_node(args.name, cfg, setup, INTERFACE)
