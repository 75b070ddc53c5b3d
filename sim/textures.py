"""Procedural textures of the synthetic lab, deterministic for a seed.

Every function returns a :class:`~geometry.mesh.Texture` (RGB uint8 image + metres per texel).
Boards and tags are generated with OpenCV's own generators, so what the station detects is
exactly what a printer would have printed.
"""
from __future__ import annotations

import cv2
import numpy as np

from geometry.mesh import Texture

__all__ = ["smooth_noise", "plain", "fabric", "wood_floor", "plaster_wall", "apriltag",
           "charuco_board", "checker_board", "APRILTAG_FAMILY"]

APRILTAG_FAMILY = "tag36h11"


def smooth_noise(rng: np.random.Generator, h: int, w: int, scales_px=(64, 16, 4), weights=(0.6, 0.3, 0.1)) -> np.ndarray:
    """Zero-mean multi-octave value noise of shape (h, w), float32, roughly unit range."""
    out = np.zeros((h, w), np.float32)
    for s, wt in zip(scales_px, weights):
        gh, gw = max(2, h // s + 2), max(2, w // s + 2)
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        out += wt * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    return out


def _size_px(extent_m: float, texel_m: float) -> int:
    return max(2, int(round(extent_m / texel_m)))


def _rgb(image: np.ndarray, texel_m: float, name: str) -> Texture:
    return Texture(image, texel_m, name, channels="rgb")


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img, 0, 255).astype(np.uint8)


def plain(rgb, texel_m: float = 0.05, name: str = "plain") -> Texture:
    return _rgb(np.full((2, 2, 3), rgb, np.uint8), texel_m, name)


def fabric(rng, width_m: float, height_m: float, rgb, *, texel_m: float = 0.005, contrast: float = 25.0,
           name: str = "fabric") -> Texture:
    h, w = _size_px(height_m, texel_m), _size_px(width_m, texel_m)
    n = smooth_noise(rng, h, w, (32, 8, 2), (0.5, 0.3, 0.2))
    img = np.asarray(rgb, np.float32)[None, None] + contrast * n[..., None]
    return _rgb(_to_u8(img), texel_m, name)


def wood_floor(rng, width_m: float, depth_m: float, *, texel_m: float = 0.005) -> Texture:
    """Planks 0.2 m wide along the texture's u axis, each its own tone, with grain."""
    h, w = _size_px(depth_m, texel_m), _size_px(width_m, texel_m)
    plank_px = _size_px(0.2, texel_m)
    rows = np.arange(h) // plank_px
    n_planks = int(rows.max()) + 1
    tone = rng.uniform(-25, 25, n_planks).astype(np.float32)
    base = np.array([150, 110, 70], np.float32)
    grain = smooth_noise(rng, h, w, (256, 64, 8), (0.2, 0.3, 0.5))
    streak = cv2.resize(rng.standard_normal((h, max(2, w // 40))).astype(np.float32), (w, h))
    img = base + (tone[rows][:, None] + 18 * grain + 10 * streak)[..., None] * np.array([1.0, 0.8, 0.6], np.float32)
    img[(np.arange(h) % plank_px) < 2] *= 0.55        # the gaps between planks
    return _rgb(_to_u8(img), texel_m, "wood_floor")


def plaster_wall(rng, width_m: float, height_m: float, *, texel_m: float = 0.005, n_posters: int = 3) -> Texture:
    """Off-white plaster with a few posters (textured rectangles) for visual features."""
    h, w = _size_px(height_m, texel_m), _size_px(width_m, texel_m)
    img = np.float32(215) + 8 * smooth_noise(rng, h, w, (128, 32, 4))[..., None] + np.array([5, 2, -6], np.float32)
    for _ in range(n_posters):
        pw, ph = _size_px(rng.uniform(0.5, 1.1), texel_m), _size_px(rng.uniform(0.6, 1.0), texel_m)
        x0 = int(rng.integers(0, max(1, w - pw)))
        y0 = int(rng.integers(int(0.15 * h), max(int(0.15 * h) + 1, int(0.55 * h) - ph // 2)))
        colour = rng.uniform(40, 220, 3).astype(np.float32)
        poster = colour + 60 * smooth_noise(rng, ph, pw, (48, 12, 3))[..., None] * rng.uniform(0.3, 1.0, 3)
        img[y0:y0 + ph, x0:x0 + pw] = poster[: h - y0, : w - x0]
    return _rgb(_to_u8(img), texel_m, "plaster_wall")


def apriltag(tag_id: int, tag_size_m: float, *, cell_px: int = 16) -> Texture:
    """A tag36h11 tag on white paper one cell wider on every side.

    ``tag_size_m`` is the edge of the black square (8 cells), the size the AprilTag
    library's pose estimation takes; the paper is 10 cells, so the texture spans
    ``tag_size_m * 10 / 8``.
    """
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    marker = cv2.aruco.generateImageMarker(d, int(tag_id), 8 * cell_px, borderBits=1)
    paper = np.full((10 * cell_px, 10 * cell_px), 255, np.uint8)
    paper[cell_px:9 * cell_px, cell_px:9 * cell_px] = marker
    return _rgb(np.repeat(paper[..., None], 3, axis=2), tag_size_m / (8 * cell_px), f"tag{tag_id}")


def _dictionary(name: str):
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def charuco_board(squares_x: int, squares_y: int, square_m: float, marker_m: float, dictionary: str,
                  *, square_px: int = 64, margin_squares: float = 0.5) -> Texture:
    """A ChArUco board as OpenCV generates it, with a white margin around the pattern."""
    board = cv2.aruco.CharucoBoard((squares_x, squares_y), square_m, marker_m, _dictionary(dictionary))
    pattern = board.generateImage((squares_x * square_px, squares_y * square_px), marginSize=0, borderBits=1)
    return _rgb(_with_margin(pattern, int(round(margin_squares * square_px))), square_m / square_px, "charuco")


def checker_board(inner_cols: int, inner_rows: int, square_m: float, *, square_px: int = 64,
                  margin_squares: float = 0.5) -> Texture:
    """A chessboard of (inner_cols + 1) × (inner_rows + 1) squares, top-left square black."""
    sy, sx = inner_rows + 1, inner_cols + 1
    cells = (np.add.outer(np.arange(sy), np.arange(sx)) % 2).astype(np.uint8) * 255
    pattern = np.kron(cells, np.ones((square_px, square_px), np.uint8))
    return _rgb(_with_margin(pattern, int(round(margin_squares * square_px))), square_m / square_px, "checker")


def _with_margin(grey: np.ndarray, margin_px: int) -> np.ndarray:
    out = cv2.copyMakeBorder(grey, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
    return np.repeat(out[..., None], 3, axis=2)
