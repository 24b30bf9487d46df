"""Camera adapter logic, without the rig: sources, calibration, mono conversion, timestamps, reconnect.

Sources (`--source`): an integer is a device index (V4L2 /dev/videoN), a string containing `!` is a
GStreamer pipeline (needs an OpenCV built with GStreamer), an existing file is a video file, anything
else (rtsp://, http://, a device path that may appear later) is a live stream.

Timestamps: a video file's frames carry CAP_PROP_POS_MSEC (the frame's presentation time); the
first frame is mapped onto the wall clock when it is read and the rest keep their recorded spacing
(playback is paced to it). Live sources are stamped with the wall clock when the frame is returned
(the exposure ended a little earlier: the USB / driver latency, typically 10-40 ms, is not removed).

Live sources that stop delivering are released and reopened with exponential back-off; a file ends
the adapter at its end, or restarts from the beginning with loop=True (stamps keep increasing).
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np


# ------------------------------------------------------------------ calibration
@dataclass(frozen=True)
class Calibration:
    """Pinhole intrinsics at a given image size (sensor_msgs/CameraInfo fields)."""

    width: int
    height: int
    k: tuple[float, ...]  # row-major 3x3
    d: tuple[float, ...] = ()
    distortion_model: str = "plumb_bob"

    def __post_init__(self) -> None:
        if len(self.k) != 9:
            raise ValueError(f"camera matrix must have 9 entries, got {len(self.k)}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    def scaled(self, width: int, height: int) -> Calibration:
        """The intrinsics of the same camera with the image resized to width x height."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        k = list(self.k)
        k[0], k[1], k[2] = k[0] * sx, k[1] * sx, (k[2] + 0.5) * sx - 0.5  # pixel centres at integers
        k[4], k[5] = k[4] * sy, (k[5] + 0.5) * sy - 0.5
        return replace(self, width=width, height=height, k=tuple(k))

    def info_fields(self) -> dict[str, Any]:
        k = self.k
        p = (k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0)
        return {"width": self.width, "height": self.height, "distortion_model": self.distortion_model,
                "d": list(self.d), "k": tuple(k), "r": (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), "p": p}


def calibration_from_config(cfg: dict[str, Any]) -> Calibration:
    """camera.width, camera.height, camera.fov_deg: square pixels, centred principal point, no distortion."""
    c = cfg["camera"]
    w, h = int(c["width"]), int(c["height"])
    f = 0.5 * w / math.tan(math.radians(c["fov_deg"]) / 2.0)
    return Calibration(w, h, (f, 0.0, (w - 1) / 2.0, 0.0, f, (h - 1) / 2.0, 0.0, 0.0, 1.0), (0.0,) * 5)


def _matrix(value: Any) -> list[float]:
    if isinstance(value, dict):  # ROS / OpenCV YAML: {rows, cols, data}
        value = value["data"]
    return [float(x) for x in np.asarray(value, dtype=float).ravel()]


def _first(data: dict[str, Any], *names: str) -> Any:
    for n in names:
        if n in data and data[n] is not None:
            return data[n]
    return None


def calibration_from_mapping(data: dict[str, Any], source: str = "calibration") -> Calibration:
    """Accepts JSON {"K", "D", "width", "height"} (or "size": [w, h]) and the ROS camera_info YAML
    keys (image_width, image_height, camera_matrix, distortion_coefficients, distortion_model)."""
    k = _first(data, "K", "k", "camera_matrix")
    if k is None:
        raise ValueError(f"{source}: no camera matrix (K, k or camera_matrix)")
    d = _first(data, "D", "d", "distortion_coefficients", "dist_coeffs")
    size = _first(data, "size", "image_size")
    width = _first(data, "width", "image_width")
    height = _first(data, "height", "image_height")
    if size is not None and (width is None or height is None):
        width, height = size[0], size[1]
    if width is None or height is None:
        raise ValueError(f"{source}: no image size (width/height, image_width/image_height or size)")
    return Calibration(int(width), int(height), tuple(_matrix(k)), tuple(_matrix(d)) if d is not None else (),
                       str(_first(data, "distortion_model") or "plumb_bob"))


def load_calibration(path: str | Path) -> Calibration:
    """A calibration file: JSON, ROS camera_info YAML, or OpenCV FileStorage YAML/XML (!!opencv-matrix)."""
    p = Path(path)
    text = p.read_text()
    if p.suffix.lower() == ".json":
        return calibration_from_mapping(json.loads(text), str(p))
    if text.lstrip().startswith(("%YAML:1.0", "<?xml")) or "!!opencv-matrix" in text:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        try:
            k = fs.getNode("camera_matrix").mat()
            if k is None:
                raise ValueError(f"{p}: no camera_matrix node")
            d = fs.getNode("distortion_coefficients").mat()
            data = {"K": k, "D": d if d is not None else [],
                    "width": int(fs.getNode("image_width").real()), "height": int(fs.getNode("image_height").real())}
        finally:
            fs.release()
        return calibration_from_mapping(data, str(p))
    from ruamel.yaml import YAML

    return calibration_from_mapping(dict(YAML(typ="safe").load(text)), str(p))


# ------------------------------------------------------------------ images
def to_mono(frame: np.ndarray) -> np.ndarray:
    """Any OpenCV frame (grey, BGR, BGRA; 8 or 16 bit) as a contiguous mono8 image."""
    img = frame
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(img)


def fit_size(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize to width x height when needed (area averaging when shrinking)."""
    h, w = img.shape[:2]
    if (w, h) == (width, height):
        return img
    interp = cv2.INTER_AREA if width < w else cv2.INTER_LINEAR
    return cv2.resize(img, (width, height), interpolation=interp)


# ------------------------------------------------------------------ sources and timing
def classify(source: str) -> str:
    """device, pipeline, file or stream."""
    if source.strip().lstrip("-").isdigit():
        return "device"
    if "!" in source:
        return "pipeline"
    if Path(source).is_file():
        return "file"
    return "stream"


def open_capture(source: str, kind: str) -> cv2.VideoCapture:
    if kind == "device":
        return cv2.VideoCapture(int(source))
    if kind == "pipeline":
        return cv2.VideoCapture(source, cv2.CAP_GSTREAMER)
    return cv2.VideoCapture(source)


@dataclass
class Backoff:
    """Reconnect delays: initial, doubled after each failure, capped; reset after a good frame."""

    initial: float = 0.25
    maximum: float = 8.0
    factor: float = 2.0
    _next: float = field(default=0.0, init=False)

    def next(self) -> float:
        delay = self._next or self.initial
        self._next = min(delay * self.factor, self.maximum)
        return delay

    def reset(self) -> None:
        self._next = 0.0


@dataclass
class RateLimit:
    """Pass a frame only when 1/rate has elapsed since the last one passed (5 % tolerance)."""

    rate_hz: float = 0.0
    _last: int | None = field(default=None, init=False)

    def accept(self, t_ns: int) -> bool:
        if self.rate_hz <= 0:
            return True
        if self._last is not None and t_ns - self._last < 0.95e9 / self.rate_hz:
            return False
        self._last = t_ns
        return True


@dataclass
class FileClock:
    """Maps a file's presentation times (ms) onto wall time: the first frame at the wall time it
    was read, the others at their recorded offsets; a restart (loop) continues after the last frame."""

    _origin_ns: int | None = field(default=None, init=False)
    _last_pos_ms: float = field(default=-1.0, init=False)
    _period_ms: float = field(default=0.0, init=False)

    def stamp(self, pos_ms: float, wall_ns: int) -> int:
        if self._origin_ns is None:
            self._origin_ns = wall_ns - round(pos_ms * 1e6)
        elif pos_ms <= self._last_pos_ms:  # looped back to the start
            self._origin_ns += round((self._last_pos_ms + self._period_ms - pos_ms) * 1e6)
        elif self._last_pos_ms >= 0:
            self._period_ms = pos_ms - self._last_pos_ms
        self._last_pos_ms = pos_ms
        return self._origin_ns + round(pos_ms * 1e6)


@dataclass(frozen=True)
class Frame:
    image: np.ndarray
    stamp_ns: int  # Unix time (ns): capture time of a live frame, mapped presentation time of a file frame
    index: int


class FrameSource:
    """Frames of one source until it ends (file) or `stop` is set; live sources reconnect.

    on_event(code, text) reports camera.opened, camera.lost, camera.reopen_failed, camera.eof."""

    def __init__(self, source: str, *, loop: bool = False, backoff: Backoff | None = None,
                 opener: Callable[[str, str], Any] = open_capture, clock: Callable[[], int] = time.time_ns,
                 sleep: Callable[[float], None] | None = None,
                 on_event: Callable[[str, str], None] | None = None) -> None:
        self.source = source
        self.kind = classify(source)
        self.loop = loop
        self.backoff = backoff or Backoff()
        self.opener = opener
        self.clock = clock
        self.on_event = on_event or (lambda code, text: None)
        self.reconnects = 0
        self.frames_read = 0
        self._sleep = sleep
        self._stop = threading.Event()

    def _wait(self, seconds: float) -> None:
        if seconds <= 0:
            return
        if self._sleep is not None:
            self._sleep(seconds)
        else:
            self._stop.wait(seconds)

    def _open(self) -> Any:
        cap = self.opener(self.source, self.kind)
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            return None
        self.on_event("camera.opened", f"{self.kind} {self.source}")
        return cap

    def frames(self, stop: threading.Event | None = None) -> Iterator[Frame]:
        if stop is not None:
            self._stop = stop
        if self.kind == "file":
            yield from self._file_frames()
        else:
            yield from self._live_frames()

    def _file_frames(self) -> Iterator[Frame]:
        cap = self._open()
        if cap is None:
            raise OSError(f"cannot open video file {self.source}")
        clock = FileClock()
        try:
            while not self._stop.is_set():
                ok, img = cap.read()
                if not ok:
                    if not self.loop:
                        self.on_event("camera.eof", f"end of {self.source} after {self.frames_read} frames")
                        return
                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    ok, img = cap.read()
                    if not ok:
                        raise OSError(f"cannot restart {self.source}")
                stamp = clock.stamp(float(cap.get(cv2.CAP_PROP_POS_MSEC)), self.clock())
                self._wait((stamp - self.clock()) / 1e9)  # play the file at its recorded pace
                self.frames_read += 1
                yield Frame(img, stamp, self.frames_read - 1)
        finally:
            cap.release()

    def _live_frames(self) -> Iterator[Frame]:
        cap = None
        try:
            while not self._stop.is_set():
                if cap is None:
                    cap = self._open()
                    if cap is None:
                        delay = self.backoff.next()
                        self.on_event("camera.reopen_failed", f"cannot open {self.source}; retry in {delay:.2f} s")
                        self._wait(delay)
                        continue
                ok, img = cap.read()
                if not ok or img is None:
                    cap.release()
                    cap = None
                    self.reconnects += 1
                    delay = self.backoff.next()
                    self.on_event("camera.lost", f"{self.source} stopped delivering frames; reopening in "
                                  f"{delay:.2f} s")
                    self._wait(delay)
                    continue
                self.backoff.reset()
                self.frames_read += 1
                yield Frame(img, self.clock(), self.frames_read - 1)
        finally:
            if cap is not None:
                cap.release()
