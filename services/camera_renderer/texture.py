"""Deck textures: a periodic grey image with a metric pixel size and its mip pyramid.

The texture lies on the deck plane and moves with it. Texture pixel (column j, row i) of pyramid
level L has its centre at deck coordinates (u, v) = (j, i) * metres_per_pixel * 2**L, where u runs
along world north (x) and v along world east (y) from the deck origin (x_G, y_G). The image is
periodic (tiled): its period in metres is (width, height) * metres_per_pixel of level 0.

Two sources:

* :func:`random_board` - the default, a seeded board of random-grey squares summed over several
  octaves ("textures are made of random contrasts", Section VI and Fig. 2b of the paper), so that a
  320 px / 30 deg camera finds trackable detail at any height from 0.3 m to 3 m;
* :func:`load_texture` - any image file (or array) with a given metric pixel size, tiled.

Rendering picks the pyramid level whose texel matches the ground sampling distance (anti-aliasing,
see :meth:`Texture.level_for`).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

__all__ = ["Texture", "build_pyramid", "default_texture", "load_texture", "random_board"]


# Wrap-around margin (texels) added on every side of each level for rendering: the footprint of a
# 320 px frame spans at most ~2 texels per pixel of the level in use (plus tilt), so with this
# margin cv2.warpPerspective samples in range (fast path) wherever the nadir is in the tile.
WRAP_PAD = 640


@dataclass(frozen=True, eq=False)
class Texture:
    """A periodic grey texture and its pyramid (levels[0] is the finest, uint8, C-contiguous)."""

    levels: tuple[np.ndarray, ...]
    metres_per_pixel: float  # size of a level-0 texel (m)
    name: str = "texture"
    pad: int = WRAP_PAD
    # The padded levels are kept on disk under this key (cache_dir()) and mapped read-only at start:
    # building them (58 MB for the default board) cost a tenth of a second at every start.
    cache_key: str | None = None
    padded: tuple[np.ndarray, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        p = self.pad

        def build() -> tuple[np.ndarray, ...]:
            return tuple(cv2.copyMakeBorder(lv, p, p, p, p, cv2.BORDER_WRAP) for lv in self.levels)

        shapes = [(lv.shape[0] + 2 * p, lv.shape[1] + 2 * p) for lv in self.levels]
        padded = build() if self.cache_key is None else _cached_levels(f"{self.cache_key}-pad{p}", shapes, build)
        object.__setattr__(self, "padded", padded)

    @property
    def period_m(self) -> tuple[float, float]:
        """Tiling period (along u = world x, along v = world y) in metres."""
        h, w = self.levels[0].shape
        return w * self.metres_per_pixel, h * self.metres_per_pixel

    def texel_m(self, level: int) -> float:
        """Texel size of pyramid level ``level`` (m)."""
        return self.metres_per_pixel * (1 << level)

    def level_for(self, gsd_m: float) -> float:
        """Continuous mip level for a ground sampling distance ``gsd_m`` (m per image pixel).

        Level L has texels of ``metres_per_pixel * 2**L``; the returned value is
        ``log2(gsd / metres_per_pixel)`` clipped to [0, n_levels - 1]: its integer part is the finest
        level not coarser than a pixel, its fraction the blend weight towards the next level.
        """
        if gsd_m <= 0.0:
            return 0.0
        lvl = math.log2(gsd_m / self.metres_per_pixel)
        return min(max(lvl, 0.0), float(len(self.levels) - 1))


def build_pyramid(image: np.ndarray, max_levels: int = 10, min_size: int = 16) -> tuple[np.ndarray, ...]:
    """Mip pyramid by cv2.pyrDown with wrap-around borders (the texture is periodic).

    Halving stops before a side would drop below ``min_size`` or become odd (an odd side would break
    the period of the coarser level).
    """
    levels: list[np.ndarray] = [np.ascontiguousarray(image, dtype=np.uint8)]
    while len(levels) < max_levels:
        h, w = levels[-1].shape
        if h % 2 or w % 2 or h // 2 < min_size or w // 2 < min_size:
            break
        levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_WRAP))
    return tuple(levels)


def random_board(
    seed: int = 0,
    size_px: int = 4096,
    metres_per_pixel: float = 0.001,
    min_square_px: int = 2,
    max_square_px: int = 512,
    contrast_std: float = 45.0,
) -> Texture:
    """Seeded random-contrast board: a sum of random-grey square patterns at octave scales.

    Octave k is a grid of squares of side ``min_square_px * 2**k`` texels, each of a uniform random
    grey, all octaves with equal amplitude (a roughly scale-invariant, 1/f-like spectrum). With the
    defaults (1 mm texels, squares 2 mm to 0.512 m, period 4.096 m) a 30 deg, 320 px camera sees
    squares of 4 px up to a fraction of its footprint from 0.3 m (footprint 0.16 m) to 3 m (1.6 m).
    ``size_px`` must be a multiple of ``max_square_px`` and both powers of two, so that every
    octave tiles with the texture period. Deterministic for a seed.
    """
    if size_px % max_square_px or max_square_px % min_square_px:
        raise ValueError("size_px must be a multiple of max_square_px, itself a multiple of min_square_px")
    key = f"random_board-v1-{seed}-{size_px}-{min_square_px}-{max_square_px}-{contrast_std!r}"
    img = _cached(key, lambda: _board_image(seed, size_px, min_square_px, max_square_px, contrast_std))
    return Texture(build_pyramid(img), metres_per_pixel, name=f"random_board(seed={seed})", cache_key=key)


def cache_dir() -> Path:
    """Where generated textures are kept: $RIG_CACHE_DIR, else $XDG_CACHE_HOME/vtol-flow-rig, else
    ~/.cache/vtol-flow-rig (a restarted camera renderer loads its texture instead of rebuilding it)."""
    if os.environ.get("RIG_CACHE_DIR"):
        return Path(os.environ["RIG_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "vtol-flow-rig"


def _cache_path(key: str) -> Path:
    return cache_dir() / "textures" / (hashlib.sha256(key.encode()).hexdigest()[:24] + ".npy")


def _store(path: Path, img: np.ndarray) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
        np.save(tmp, img)
        os.replace(tmp, path)  # atomic: a concurrent reader sees the whole file or none
    except OSError:
        pass  # a read-only home: build it every time


BOARDS_KEPT = 16  # board images that stay in the cache (16 MB each for the default board)


def _cached(key: str, build: Callable[[], np.ndarray]) -> np.ndarray:
    """The image stored under `key`, or built and stored. Only the BOARDS_KEPT images used last are
    kept: every run seed has a board of its own."""
    path = _cache_path(key)
    try:
        img = np.load(path)
        _touch(path)
        return img
    except (OSError, ValueError):
        pass  # not there yet, or unreadable: build it
    img = build()
    _store(path, img)
    _touch(path)
    _evict(list(path.parent.glob("*.npy")), BOARDS_KEPT)
    return img


PADDED_SETS_KEPT = 4  # textures whose padded levels stay in the cache (58 MB each for the default board)


def _cached_levels(key: str, shapes: list[tuple[int, int]],
                   build: Callable[[], tuple[np.ndarray, ...]]) -> tuple[np.ndarray, ...]:
    """Arrays of `shapes` (uint8) mapped read-only from the cache, or built and stored there. The
    padded levels of the PADDED_SETS_KEPT textures used last are kept: every run seed has a board of
    its own, and a sweep over seeds must not fill the disk with them."""
    folder = cache_dir() / "textures" / "padded" / hashlib.sha256(key.encode()).hexdigest()[:24]
    paths = [folder / f"L{i}.npy" for i in range(len(shapes))]
    try:
        levels = tuple(np.load(path, mmap_mode="r") for path in paths)
        if [lv.shape for lv in levels] == shapes and all(lv.dtype == np.uint8 for lv in levels):
            _touch(folder)  # used: the last to go
            return levels
    except (OSError, ValueError):
        pass  # not there yet, or unreadable: build them
    built = build()
    for path, lv in zip(paths, built, strict=True):
        _store(path, lv)
    _touch(folder)
    _evict_padded(folder.parent)
    return built


def _touch(path: Path) -> None:
    # The clock's nanoseconds, not the file system's own (coarser) time of the last change: the
    # eviction orders the entries by it.
    now = time.time_ns()
    with contextlib.suppress(OSError):
        os.utime(path, ns=(now, now))


def _used_ns(path: Path) -> int:
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return 0  # gone already


def _evict(entries: list[Path], kept: int) -> None:
    """Remove all but the `kept` entries (files, or folders of files) used last. A process that has
    one mapped keeps its mapping; one that finds it gone builds it again."""
    for old in sorted(entries, key=_used_ns, reverse=True)[kept:]:
        if old.is_dir():
            for f in old.glob("*"):
                f.unlink(missing_ok=True)
            with contextlib.suppress(OSError):  # another process is writing there: the next eviction takes it
                old.rmdir()
        else:
            old.unlink(missing_ok=True)


def _evict_padded(root: Path) -> None:
    """Remove the padded levels of all but the PADDED_SETS_KEPT textures used last."""
    try:
        _evict(list(root.iterdir()), PADDED_SETS_KEPT)
    except OSError:
        return


def _board_image(seed: int, size_px: int, min_square_px: int, max_square_px: int,
                 contrast_std: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    acc = np.zeros((size_px, size_px), np.float32)
    n_oct = 0
    side = min_square_px
    while side <= max_square_px:
        n = size_px // side
        small = rng.random((n, n), dtype=np.float32) - 0.5
        acc += cv2.resize(small, (size_px, size_px), interpolation=cv2.INTER_NEAREST)
        n_oct += 1
        side *= 2
    # Each octave is uniform on [-0.5, 0.5] (std 1/sqrt(12)); normalise the sum to contrast_std.
    scale = contrast_std / math.sqrt(n_oct / 12.0)
    return np.clip(acc * scale + 128.0, 0.0, 255.0).astype(np.uint8)


@functools.lru_cache(maxsize=4)
def default_texture(seed: int = 0) -> Texture:
    """The default random board for ``seed`` (cached in memory, and its image on disk: cache_dir())."""
    return random_board(seed)


def load_texture(source: str | Path | np.ndarray, metres_per_pixel: float, name: str | None = None) -> Texture:
    """Texture from an image file (any format OpenCV reads; colour is converted to grey) or an array.

    The image is tiled; it is cropped to sides that are multiples of 2**k (k up to 4) so that the
    pyramid keeps its period.
    """
    img: np.ndarray | None
    if isinstance(source, np.ndarray):
        img = source
        label = name or "array"
    else:
        img = cv2.imread(str(source), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise FileNotFoundError(f"cannot read texture image {source}")
        label = name or Path(source).name
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    h, w = img.shape
    m = 16
    while m > 1 and (h < 2 * m or w < 2 * m):
        m //= 2
    img = img[: h - h % m, : w - w % m]
    return Texture(build_pyramid(img), float(metres_per_pixel), name=label)
