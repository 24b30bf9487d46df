"""Camera adapter: OpenCV capture logic through the real library, and a rig driven by a video file.

The video is written with cv2.VideoWriter (FFV1, lossless) from the camera renderer over a known
motion: 2 m above a still deck, level, moving at 0.4 m/s along world x, so the flow is w = (0.2, 0, 0).
The rig runs in real time without camera-renderer; the adapter replays the file into it.
"""

from __future__ import annotations

import json
import subprocess
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.adapters.camera_source import (
    Backoff,
    FileClock,
    FrameSource,
    RateLimit,
    calibration_from_config,
    classify,
    fit_size,
    load_calibration,
    to_mono,
)
from rig.config import load
from tests.conftest import ROOT, RigProcess, rig_cmd, rig_env

FPS = 30.0
HEIGHT = 2.0
VX = 0.4
VZ = 0.15  # (m/s, NED: descending) the level camera of the video sinks from HEIGHT: w_z = VZ / h > 0


def height_at(i: float) -> float:
    return HEIGHT - VZ * i / FPS


def write_video(path: Path, frames: int = 105, seed: int = 1, size: tuple[int, int] = (320, 240)) -> Path:
    from services.camera_renderer.render import Renderer
    from services.camera_renderer.texture import default_texture

    r = Renderer(width=size[0], height=size[1], fov_deg=30.0, texture=default_texture(seed), blur_sigma_px=1.0,
                 noise_std=1.0, seed=seed)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), FPS, size, isColor=False)
    assert w.isOpened()
    for i in range(frames):
        t = i / FPS
        w.write(r.render((VX * t, 0.0, -height_at(i)), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), frame_index=i))
    w.release()
    return path


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_video(tmp_path_factory.mktemp("video") / "deck.avi")


# ------------------------------------------------------------------ logic, through OpenCV
def test_calibration_files_json_ros_yaml_and_opencv_yaml(tmp_path: Path) -> None:
    k = [400.0, 0.0, 319.5, 0.0, 401.0, 239.5, 0.0, 0.0, 1.0]
    d = [-0.1, 0.01, 0.0, 0.0, 0.0]
    (tmp_path / "c.json").write_text(json.dumps({"K": [k[:3], k[3:6], k[6:]], "D": d, "width": 640, "height": 480}))
    (tmp_path / "c.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: down\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {k}\n"
        f"distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: {d}\n")
    fs = cv2.FileStorage(str(tmp_path / "cv.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.array(k).reshape(3, 3))
    fs.write("distortion_coefficients", np.array(d).reshape(1, 5))
    fs.release()
    for name in ("c.json", "c.yaml", "cv.yaml"):
        c = load_calibration(tmp_path / name)
        assert (c.width, c.height, c.k, c.d) == (640, 480, tuple(k), tuple(d)), name
    half = load_calibration(tmp_path / "c.json").scaled(320, 240)
    assert half.k[0] == 200.0 and half.k[4] == 200.5
    assert half.k[2] == pytest.approx(159.5) and half.k[5] == pytest.approx(119.5)  # still the image centre
    (tmp_path / "bad.json").write_text(json.dumps({"K": k}))
    with pytest.raises(ValueError, match="image size"):
        load_calibration(tmp_path / "bad.json")


def test_config_intrinsics_match_the_renderer() -> None:
    from services.camera_renderer.render import Renderer

    cfg = load()
    calib = calibration_from_config(cfg)
    info = Renderer(width=cfg["camera"]["width"], height=cfg["camera"]["height"],
                    fov_deg=cfg["camera"]["fov_deg"]).camera_info()
    assert calib.k == pytest.approx(tuple(info["k"])) and (calib.width, calib.height) == (info["width"], info["height"])


def test_mono_conversion_and_resize() -> None:
    bgr = np.zeros((4, 6, 3), np.uint8)
    bgr[..., 2] = 255  # pure red
    assert to_mono(bgr).shape == (4, 6) and int(to_mono(bgr)[0, 0]) == 76  # ITU-R 601 luma of red
    assert int(to_mono(np.full((4, 6, 4), 200, np.uint8))[0, 0]) == 200
    assert int(to_mono(np.full((4, 6), 0x1234, np.uint16))[0, 0]) == 0x12
    assert to_mono(np.full((4, 6, 1), 9, np.uint8)).shape == (4, 6)
    big = np.arange(640 * 480, dtype=np.uint32).reshape(480, 640).astype(np.uint8)
    assert fit_size(big, 320, 240).shape == (240, 320) and fit_size(big, 640, 480) is big


def test_file_clock_rate_limit_backoff_and_classify(tmp_path: Path) -> None:
    clock = FileClock()
    assert clock.stamp(0.0, 1_000_000_000) == 1_000_000_000
    assert clock.stamp(33.0, 5_000_000_000) == 1_033_000_000  # recorded spacing, not arrival
    assert clock.stamp(66.0, 0) == 1_066_000_000
    assert clock.stamp(0.0, 0) == 1_099_000_000  # loop: continues one period after the last frame
    limit = RateLimit(10.0)
    assert [limit.accept(t * 33_333_333) for t in range(7)] == [True, False, False, True, False, False, True]
    b = Backoff(initial=0.5, maximum=3.0)
    assert [b.next() for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    b.reset()
    assert b.next() == 0.5
    (tmp_path / "v.avi").write_bytes(b"")
    assert [classify(s) for s in ("0", "2", str(tmp_path / "v.avi"), "videotestsrc ! appsink", "rtsp://cam/1",
                                  str(tmp_path / "later.avi"))] == ["device", "device", "file", "pipeline", "stream",
                                                                     "stream"]


def test_file_source_reads_stamps_and_stops_at_the_end(video: Path) -> None:
    now = [10**18]
    waits: list[float] = []
    src = FrameSource(str(video), clock=lambda: now[0], sleep=waits.append)
    frames = list(src.frames())
    assert len(frames) == 105 and src.frames_read == 105
    steps = np.diff([f.stamp_ns for f in frames])
    assert np.allclose(steps, 1e9 / FPS, atol=1e3)  # CAP_PROP_POS_MSEC spacing
    assert frames[0].stamp_ns == 10**18 and frames[0].image.shape == (240, 320, 3)
    assert waits and all(w > 0 for w in waits)  # paced to the recorded times
    looped = FrameSource(str(video), loop=True, clock=lambda: now[0], sleep=lambda s: None)
    stop = threading.Event()
    got = []
    for f in looped.frames(stop):
        got.append(f.stamp_ns)
        if len(got) == 130:
            stop.set()
    assert len(got) == 130 and np.all(np.diff(got) > 0)


def test_live_source_reconnects_with_backoff(tmp_path: Path, video: Path) -> None:
    """A stream that is not there yet is retried with growing delays, then read; when it stops
    delivering it is released and reopened (here the 'stream' is a file that appears late)."""
    path = tmp_path / "late.avi"
    events: list[str] = []
    delays: list[float] = []

    def sleep(s: float) -> None:
        delays.append(s)
        if len(delays) == 3:
            path.write_bytes(video.read_bytes())  # the camera comes up

    src = FrameSource(str(path), backoff=Backoff(initial=0.1, maximum=0.4), sleep=sleep,
                      on_event=lambda code, text: events.append(code))
    assert src.kind == "stream"
    stop = threading.Event()
    n = 0
    for _f in src.frames(stop):
        n += 1
        if n == 150:
            stop.set()
    assert n == 150 and src.reconnects == 1
    assert events[:4] == ["camera.reopen_failed"] * 3 + ["camera.opened"]
    assert "camera.lost" in events and events[-1] == "camera.opened"
    assert delays[:3] == [0.1, 0.2, 0.4] and delays[3] == 0.1  # reset after good frames


# ------------------------------------------------------------------ the rig on a video file
def test_video_file_drives_the_flow_estimator_and_controller(video: Path, tmp_path: Path) -> None:
    out = tmp_path / "rig"
    # The plant may tilt 0.1 deg at most: the estimator takes its attitude for the camera's, and the video's
    # camera is level (a tilted plant would bend the plane model the flow is fitted with: ~2 tilt w_x in w_z).
    sets = ['deck.vertical=[]', f'vehicle.initial_position=[0, 0, {-HEIGHT}]', 'scenario.land_at=-1',
            'vehicle.model="translational"', 'vehicle.max_tilt_deg=0.1']
    args = [a for s in sets for a in ("--set", s)]
    rig = RigProcess(out, "--clock", "realtime", "--duration", "60", "--without", "camera-renderer", *args)
    try:
        rig.wait_ready()
        adapter = subprocess.run(rig_cmd("adapter", "camera", "--source", str(video), "--set",
                                         f'zenoh.endpoint="{rig.endpoint}"', *args),
                                 capture_output=True, text=True, timeout=60, env=rig_env(), cwd=ROOT)
    finally:
        log = rig.close()
    assert adapter.returncode == 0, adapter.stderr[-3000:]
    assert "105 frames read, 105 published" in adapter.stderr
    assert rig.proc.returncode == 0, log[-3000:]
    from rig.record.analysis import messages

    mcap = out / "rig.mcap"
    images = messages(mcap, "rig/camera/image")
    infos = messages(mcap, "rig/camera/info")
    assert len(images) == len(infos) == 105
    assert {(i.width, i.height, i.encoding, i.header.frame_id) for i in images} == {(320, 240, "mono8",
                                                                                     "camera_optical")}
    stamps = np.array([i.header.stamp.sec + i.header.stamp.nanosec * 1e-9 for i in images])
    assert np.allclose(np.diff(stamps), 1 / FPS, atol=2e-6)  # the file's timing, on the wall clock
    flow = messages(mcap, "rig/flow")
    assert len(flow) >= 100 and {f.source for f in flow} == {"vision"}
    ok = [f for f in flow if f.status == 0]
    assert len(ok) >= 0.9 * len(flow)
    w = np.array([(f.w.x, f.w.y, f.w.z) for f in ok])
    # What a correct estimator reports for each frame pair: the video's level camera moved at v = (VX, 0, VZ)
    # at height h(frame), so the flow in the camera's (= the body's) axes is v / h; the estimator turns it
    # into world axes with the live plant's attitude (the only one it knows, level to 0.1 deg): R_plant v / h.
    from protocol.frames import quaternion_to_rotation

    odom = messages(mcap, "rig/vehicle/odom")
    odom_t = np.array([o.header.stamp.sec + o.header.stamp.nanosec * 1e-9 for o in odom])
    expected = []
    for f in ok:
        t = f.header.stamp.sec + f.header.stamp.nanosec * 1e-9
        frame = (t - stamps[0]) * FPS - 0.5  # the middle of the frame pair
        q = odom[int(np.argmin(np.abs(odom_t - t)))].pose.pose.orientation
        r = np.array(quaternion_to_rotation((q.x, q.y, q.z, q.w)))
        expected.append(r @ np.array([VX, 0.0, VZ]) / height_at(frame))
    err = w - np.array(expected)
    # The median error of each axis within 5% of w_x (the accuracy asked of w_x itself, 0.01 1/s): a w_z of
    # 0, of half its size or of the wrong sign (0.04-0.17 1/s off) fails.
    tol = 0.05 * VX / HEIGHT
    assert np.all(np.abs(np.median(err, axis=0)) < tol), (np.median(err, axis=0), np.median(w, axis=0))
    assert 0.07 < np.median(w[:, 2]) < 0.1  # VZ / h for h from 2.0 to 1.5 m
    flow_stamps = {(f.header.stamp.sec, f.header.stamp.nanosec) for f in flow}
    assert flow_stamps <= {(i.header.stamp.sec, i.header.stamp.nanosec) for i in images}
    status = [s for s in messages(mcap, "rig/controller/status") if s.phase == "hover"]
    assert len(status) > 30
    used = np.array([s.w_measured.x for s in status])
    assert np.median(used) == pytest.approx(np.median(w[:, 0]), rel=0.05)  # the controller runs on that flow
    assert np.median([s.u.x for s in status]) > 0.3  # and pushes against it (eq 8: u = kP w + ...)
