"""Camera renderer: determinism, pinhole geometry, textures, camera info."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services.camera_renderer.render import Renderer
from services.camera_renderer.texture import Texture, build_pyramid, load_texture, random_board
from services.camera_renderer.trajectory import Trajectory, euler_to_matrix
from services.flow_estimator.camera import CameraModel

ROOT = Path(__file__).resolve().parents[1]


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    from protocol.frames import rotation_to_quaternion

    r = euler_to_matrix(roll, pitch, yaw)
    return rotation_to_quaternion(tuple(tuple(float(v) for v in row) for row in r))


@pytest.fixture(scope="module")
def small_board() -> Texture:
    return random_board(seed=3, size_px=1024, metres_per_pixel=0.002, max_square_px=256)


def test_render_deterministic_for_a_seed(small_board: Texture) -> None:
    pose = ((0.2, -0.1, -1.2), _quat(0.05, -0.03, 0.4), (0.0, 0.0, 0.0))
    a = Renderer(texture=small_board, seed=5).render(*pose, frame_index=7)
    b = Renderer(texture=small_board, seed=5).render(*pose, frame_index=7)
    assert a.dtype == np.uint8 and a.shape == (240, 320)
    assert a.tobytes() == b.tobytes()
    c = Renderer(texture=small_board, seed=6).render(*pose, frame_index=7)  # other noise seed
    d = Renderer(texture=small_board, seed=5).render(*pose, frame_index=8)  # other frame
    assert c.tobytes() != a.tobytes() and d.tobytes() != a.tobytes()
    # Noise only: the same scene within a few grey levels.
    assert np.abs(c.astype(int) - a.astype(int)).mean() < 2.0


def test_default_board_deterministic_and_seed_dependent() -> None:
    t1 = random_board(seed=1, size_px=512, max_square_px=128)
    t2 = random_board(seed=1, size_px=512, max_square_px=128)
    t3 = random_board(seed=2, size_px=512, max_square_px=128)
    assert t1.levels[0].tobytes() == t2.levels[0].tobytes()
    assert t1.levels[0].tobytes() != t3.levels[0].tobytes()
    assert 25.0 < float(t1.levels[0].std()) < 60.0  # random contrast at every octave


def _blob_texture() -> tuple[Texture, tuple[float, float]]:
    """Grey texture (4 mm texels, period 1.024 m) with one Gaussian dot at texel (100, 60)."""
    n = 256
    jj, ii = np.meshgrid(np.arange(n), np.arange(n))
    j0, i0 = 100.0, 60.0
    img = 60.0 + 150.0 * np.exp(-((jj - j0) ** 2 + (ii - i0) ** 2) / (2 * 2.0**2))
    tex = Texture(build_pyramid(img.astype(np.uint8)), 0.004, name="blob")
    return tex, (j0 * 0.004, i0 * 0.004)  # deck coordinates (u along world x, v along world y)


def _rx(a: float) -> np.ndarray:
    return np.array([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]])


def _ry(a: float) -> np.ndarray:
    return np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])


def _rz(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


# Camera axes in the body frame (FRD): image right = body right (y), image down = body backward (-x),
# optical axis = body down (z). Columns: camera x, y, z.
MOUNT_DOWN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize(
    ("roll", "pitch", "yaw", "mount_yaw"),
    [(0.0, 0.0, 0.0, None), (0.12, -0.08, 0.7, None), (-0.05, 0.15, -2.0, None), (0.05, 0.05, 0.3, 0.5)],
)
def test_texture_point_rendered_at_pinhole_projection(roll: float, pitch: float, yaw: float,
                                                      mount_yaw: float | None) -> None:
    """The expected pixel comes from the geometry alone: the camera is put on the ray through the dot
    whose direction in camera axes is (0.05, -0.03, 1), so a pinhole camera sees the dot at
    (cx + 0.05 fx, cy - 0.03 fy), principal point at the image centre, pixel centres at integers."""
    tex, (u, v) = _blob_texture()
    mount = MOUNT_DOWN if mount_yaw is None else _rz(mount_yaw) @ MOUNT_DOWN
    r = Renderer(texture=tex, blur_sigma_px=0.0, noise_std=0.0,
                 mounting=None if mount_yaw is None else mount)
    deck = np.array([0.31, -0.22, 0.4])
    point = deck + np.array([u, v, 0.0])
    # Body -> world (NED), aerospace ZYX, written out: R = Rz(yaw) Ry(pitch) Rx(roll); the renderer gets the
    # same attitude as a quaternion.
    r_wc = _rz(yaw) @ _ry(pitch) @ _rx(roll) @ mount
    ray = r_wc @ np.array([0.05, -0.03, 1.0])
    pos = point - ray * (1.1 / ray[2])  # 1.1 m above the deck
    img = r.render(pos, _quat(roll, pitch, yaw), deck, 0).astype(float)
    cam = r.camera
    expected = np.array([(cam.width - 1) / 2 + 0.05 * cam.fx, (cam.height - 1) / 2 - 0.03 * cam.fy])
    w = np.clip(img - 60.0, 0.0, None)
    w[w < 5.0] = 0.0
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    centroid = np.array([(w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()])
    assert np.linalg.norm(centroid - expected) < 0.1, (centroid, expected)


def test_image_up_is_body_forward(small_board: Texture) -> None:
    """Moving forward (body x = north at zero yaw) shifts the scene down the image by f dx / h."""
    r = Renderer(texture=small_board, blur_sigma_px=0.0, noise_std=0.0)
    q = (0.0, 0.0, 0.0, 1.0)
    h = 1.0
    px = 5
    dx = px * h / r.camera.fx
    a = r.render((0.3, 0.2, -h), q, (0.0, 0.0, 0.0)).astype(int)
    b = r.render((0.3 + dx, 0.2, -h), q, (0.0, 0.0, 0.0)).astype(int)
    assert np.abs(a[:-px] - b[px:]).max() <= 1
    # Moving right (body y = east) shifts it left.
    c = r.render((0.3, 0.2 + dx, -h), q, (0.0, 0.0, 0.0)).astype(int)
    assert np.abs(a[:, px:] - c[:, :-px]).max() <= 1


def test_texture_moves_with_the_deck(small_board: Texture) -> None:
    r = Renderer(texture=small_board, noise_std=0.0)
    q = _quat(0.1, 0.05, 0.2)
    a = r.render((0.3, 0.2, -1.0), q, (0.0, 0.0, 0.0))
    b = r.render((1.3, -0.3, -0.5), q, (1.0, -0.5, 0.5))  # same relative pose
    c = r.render((0.3 + 2.048, 0.2 - 4.096, -1.0), q, (0.0, 0.0, 0.0))  # whole periods away
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1
    assert np.abs(a.astype(int) - c.astype(int)).max() <= 1


def test_intrinsics_and_camera_info() -> None:
    r = Renderer(texture=random_board(0, size_px=256, max_square_px=64))
    cam = r.intrinsics()
    assert cam.width == 320 and cam.height == 240
    assert math.isclose(cam.fx, 160.0 / math.tan(math.radians(15.0)))
    assert (cam.cx, cam.cy) == (159.5, 119.5)
    info = r.camera_info()
    assert info["d"] == [0.0] * 5 and info["r"] == np.eye(3).ravel().tolist()
    assert info["k"] == cam.K.ravel().tolist() and len(info["p"]) == 12
    back = CameraModel.from_camera_info(info)
    assert np.allclose(back.K, cam.K) and (back.width, back.height) == (320, 240)


def test_pyramid_and_level_choice(small_board: Texture) -> None:
    lv = small_board.levels
    assert [x.shape[0] for x in lv[:3]] == [1024, 512, 256]
    assert small_board.period_m == pytest.approx((2.048, 2.048))
    assert small_board.level_for(0.002) == pytest.approx(0.0)
    assert small_board.level_for(0.006) == pytest.approx(math.log2(3.0))
    assert small_board.level_for(1e-5) == 0.0 and small_board.level_for(10.0) == len(lv) - 1


def test_load_texture_file_and_array() -> None:
    tex = load_texture(ROOT / "rig" / "experiments" / "textures" / "gravel.png", 0.002)
    assert tex.levels[0].shape == (512, 512) and tex.period_m == pytest.approx((1.024, 1.024))
    arr = load_texture(np.zeros((100, 90, 3), np.uint8), 0.01)
    assert arr.levels[0].shape == (96, 80)  # cropped to multiples of 16
    with pytest.raises(FileNotFoundError):
        load_texture(ROOT / "no_such_texture.png", 0.001)


def test_pad_over_ground(small_board: Texture) -> None:
    ground = load_texture(np.full((64, 64), 20, np.uint8), 0.01)
    r = Renderer(texture=small_board, noise_std=0.0, blur_sigma_px=0.0, pad_size_m=0.3, ground_texture=ground)
    img = r.render((0.0, 0.0, -1.0), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    # Footprint ~0.54 m x 0.40 m: the 0.3 m pad in the middle, the dark ground at the edges.
    assert (img[:, :5] == 20).all() and (img[:, -5:] == 20).all()
    assert img[100:140, 140:180].std() > 5.0


def test_render_rejects_camera_below_deck(small_board: Texture) -> None:
    with pytest.raises(ValueError):
        Renderer(texture=small_board).render((0.0, 0.0, 0.5), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0))


def test_trajectory_truth_matches_definitions() -> None:
    tr = Trajectory(h0=2.0, wz=0.4, v_xy=(0.3, -0.1))
    w = tr.w_interval(0.0, 1.0 / 30)
    assert w == pytest.approx([0.3 / tr.height(1 / 60) * 1.0, -0.1 / tr.height(1 / 60), 0.4], rel=1e-3)
    assert tr.w_instant(0.5) == pytest.approx([0.3 / tr.height(0.5), -0.1 / tr.height(0.5), 0.4], rel=1e-6)
    fr = list(tr.frames(3, imu_rate=400.0))
    assert fr[0].w_true is None and len(fr[1].gyro) == 13


def test_the_board_image_is_cached_on_disk_and_rebuilt_when_unreadable(tmp_path: Path, monkeypatch) -> None:
    from services.camera_renderer import texture as tx

    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path))
    a = tx.random_board(11, size_px=1024, max_square_px=256)
    image = tx._cache_path("random_board-v1-11-1024-2-256-45.0")
    assert image.exists()
    assert np.array_equal(np.load(image), a.levels[0])
    assert np.array_equal(tx.random_board(11, size_px=1024, max_square_px=256).levels[0], a.levels[0])
    assert not np.array_equal(tx.random_board(12, size_px=1024, max_square_px=256).levels[0], a.levels[0])
    image.write_bytes(b"not a numpy file")
    assert np.array_equal(tx.random_board(11, size_px=1024, max_square_px=256).levels[0], a.levels[0])
    assert np.array_equal(np.load(image), a.levels[0])  # written again


def test_the_padded_levels_are_mapped_from_the_cache_equal_to_built_ones_and_rebuilt_when_damaged(
        tmp_path: Path, monkeypatch) -> None:
    import cv2

    from services.camera_renderer import texture as tx

    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path))
    built = tx.random_board(11, size_px=1024, max_square_px=256)  # builds them and stores them
    assert not isinstance(built.padded[0], np.memmap)
    p = built.pad
    for lv, padded in zip(built.levels, built.padded, strict=True):
        assert np.array_equal(padded, cv2.copyMakeBorder(lv, p, p, p, p, cv2.BORDER_WRAP))
    mapped = tx.random_board(11, size_px=1024, max_square_px=256)
    assert all(isinstance(lv, np.memmap) and not lv.flags.writeable for lv in mapped.padded)
    assert all(np.array_equal(a, b) for a, b in zip(built.padded, mapped.padded, strict=True))
    (level2,) = (tmp_path / "textures" / "padded").glob("*/L2.npy")
    np.save(level2, np.zeros((8, 8), np.uint8))  # a file of the wrong shape: built again, and stored
    again = tx.random_board(11, size_px=1024, max_square_px=256)
    assert not isinstance(again.padded[2], np.memmap)
    assert np.array_equal(again.padded[2], built.padded[2])
    assert np.array_equal(np.load(level2), built.padded[2])


def test_only_the_padded_levels_of_the_textures_used_last_stay_in_the_cache(tmp_path: Path, monkeypatch) -> None:
    from services.camera_renderer import texture as tx

    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path))
    root = tmp_path / "textures" / "padded"
    first = tx.random_board(0, size_px=256, max_square_px=64)
    for seed in range(1, tx.PADDED_SETS_KEPT):
        tx.random_board(seed, size_px=256, max_square_px=64)
    assert len(list(root.iterdir())) == tx.PADDED_SETS_KEPT
    assert isinstance(tx.random_board(0, size_px=256, max_square_px=64).padded[0], np.memmap)  # used again
    for seed in range(tx.PADDED_SETS_KEPT, tx.PADDED_SETS_KEPT + 2):  # two more: the two used longest ago go
        tx.random_board(seed, size_px=256, max_square_px=64)
    assert len(list(root.iterdir())) == tx.PADDED_SETS_KEPT
    kept = tx.random_board(0, size_px=256, max_square_px=64)
    assert isinstance(kept.padded[0], np.memmap)  # seed 0, used recently, was kept
    assert all(np.array_equal(a, b) for a, b in zip(first.padded, kept.padded, strict=True))
    assert not isinstance(tx.random_board(1, size_px=256, max_square_px=64).padded[0], np.memmap)  # evicted
    assert len(list((tmp_path / "textures").glob("*.npy"))) == tx.PADDED_SETS_KEPT + 2  # board images stay


def test_only_the_board_images_used_last_stay_in_the_cache(tmp_path: Path, monkeypatch) -> None:
    from services.camera_renderer import texture as tx

    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(tx, "BOARDS_KEPT", 3)
    images = tmp_path / "textures"

    def board(seed: int) -> np.ndarray:
        return tx._cached(f"board-{seed}", lambda: np.full((4, 4), seed, np.uint8))

    for seed in range(3):
        board(seed)
    assert len(list(images.glob("*.npy"))) == 3
    assert board(0)[0, 0] == 0  # used again: now the last to go
    board(3)
    board(4)  # two more: 1 and 2, used longest ago, go
    assert sorted(np.load(p)[0, 0] for p in images.glob("*.npy")) == [0, 3, 4]
