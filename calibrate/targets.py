"""Calibration targets: board specs, detection with sub-pixel corners, printable boards.

A board is named by a spec string:

- ``checker:COLSxROWS:SQUARE_M`` — a chessboard of COLS × ROWS *inner* corners
  (``checker:9x6:0.025`` has 10 × 7 squares of 25 mm);
- ``charuco:SQXxSQY:SQUARE_M:MARKER_M:DICT`` — a ChArUco board of SQX squares across and SQY
  down (``charuco:5x7:0.04:0.02:DICT_6X6_250``); append ``:legacy`` for a board printed by
  OpenCV < 4.6 (matters only when SQY is even).

The board frame, stated once: origin at the pattern's top-left *outer* corner, x to the right,
y down, z into the board (so a camera facing the printed side sees +z pointing away from it),
metres. The top-left square is black. A chessboard's inner corner (i, j) (column i, row j) is at
((i + 1)·square, (j + 1)·square, 0) and has id ``j·COLS + i``; a ChArUco corner's id and position
are OpenCV's (``CharucoBoard.getChessboardCorners()``), which follow the same rule.
"""
from __future__ import annotations

import argparse
import struct
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

__all__ = ["Board", "Detection", "parse_board", "detect", "render_board", "write_board", "BoardPrint",
           "add_board_parser"]

_MAX_SQUARE_M = 0.5          # larger "metres" are almost surely millimetres
_BIG_IMAGE_PX = 2000         # chessboard search runs on a downscaled copy beyond this
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)


@dataclass(frozen=True)
class Board:
    """A calibration board (see the module docstring for the frame and the ids).

    ``size`` is (inner corners across, down) for ``kind == "checker"`` and (squares across,
    down) for ``kind == "charuco"``. Lengths in metres.
    """
    kind: str
    size: tuple[int, int]
    square_m: float
    marker_m: float | None = None
    dictionary: str | None = None
    legacy: bool = False

    @property
    def spec(self) -> str:
        """The spec string this board parses from."""
        if self.kind == "checker":
            return f"checker:{self.size[0]}x{self.size[1]}:{self.square_m:g}"
        s = f"charuco:{self.size[0]}x{self.size[1]}:{self.square_m:g}:{self.marker_m:g}:{self.dictionary}"
        return s + (":legacy" if self.legacy else "")

    @property
    def squares(self) -> tuple[int, int]:
        """Squares across and down."""
        return (self.size[0] + 1, self.size[1] + 1) if self.kind == "checker" else self.size

    @property
    def corner_grid(self) -> tuple[int, int]:
        """Inner (chessboard) corners across and down."""
        sx, sy = self.squares
        return sx - 1, sy - 1

    @property
    def n_corners(self) -> int:
        cx, cy = self.corner_grid
        return cx * cy

    @property
    def extent_m(self) -> tuple[float, float]:
        """Width and height of the pattern (outer squares included), metres."""
        sx, sy = self.squares
        return sx * self.square_m, sy * self.square_m

    @property
    def is_symmetric(self) -> bool:
        """True when the pattern looks the same after a half turn, so that a chessboard's
        corner ids cannot be told from its reversed order (squares across + down even, or a
        square board). ChArUco ids come from the markers and are never ambiguous."""
        if self.kind != "checker":
            return False
        sx, sy = self.squares
        return (sx + sy) % 2 == 0 or sx == sy

    def object_points(self, ids=None) -> np.ndarray:
        """Board-frame positions (N, 3) float64 in metres of the corners ``ids`` (all corners,
        in id order, when None)."""
        if self.kind == "checker":
            cx, cy = self.corner_grid
            j, i = np.divmod(np.arange(cx * cy), cx)
            pts = np.stack([(i + 1) * self.square_m, (j + 1) * self.square_m, np.zeros(i.size)], axis=1)
        else:
            pts = np.asarray(_charuco(self.spec).getChessboardCorners(), np.float64).reshape(-1, 3)
        if ids is None:
            return pts
        ids = np.asarray(ids, dtype=np.int64).ravel()
        if ids.size and (ids.min() < 0 or ids.max() >= len(pts)):
            raise ValueError(f"corner ids must be in 0..{len(pts) - 1} for {self.spec}")
        return pts[ids]


@dataclass
class Detection:
    """Corners of one board found in one image.

    ``corners``: (N, 2) float64 pixels (pixel centres at integers), sub-pixel refined;
    ``ids``: (N,) int64 corner ids (see the module docstring); ``image_size``: (width, height).
    ``orientation_known`` is False only for a symmetric chessboard, whose ids may then be in
    either of its two half-turn orders.
    """
    corners: np.ndarray
    ids: np.ndarray
    image_size: tuple[int, int]
    orientation_known: bool = True

    def __len__(self) -> int:
        return int(self.ids.size)


def parse_board(spec: str) -> Board:
    """Parse a board spec (``checker:9x6:0.025``, ``charuco:5x7:0.04:0.02:DICT_6X6_250``)."""
    usage = ("use checker:COLSxROWS:SQUARE_M (inner corners, e.g. checker:9x6:0.025) or "
             "charuco:SQXxSQY:SQUARE_M:MARKER_M:DICT (squares, e.g. charuco:5x7:0.04:0.02:DICT_6X6_250)")
    parts = str(spec).strip().split(":")
    kind = parts[0].lower()
    if kind not in ("checker", "charuco"):
        raise ValueError(f"board spec {spec!r}: unknown kind {parts[0]!r}; {usage}")
    n_fields = 3 if kind == "checker" else 5
    legacy = False
    if kind == "charuco" and len(parts) == 6 and parts[5].lower() == "legacy":
        legacy, parts = True, parts[:5]
    if len(parts) != n_fields:
        raise ValueError(f"board spec {spec!r} has {len(parts)} fields, {kind} needs {n_fields}; {usage}")
    try:
        a, b = (int(x) for x in parts[1].lower().split("x"))
    except ValueError:
        raise ValueError(f"board spec {spec!r}: size {parts[1]!r} is not COLSxROWS; {usage}") from None
    lengths = []
    for name, text in zip(("square", "marker"), parts[2:4]):
        try:
            v = float(text)
        except ValueError:
            raise ValueError(f"board spec {spec!r}: {name} size {text!r} is not a number; {usage}") from None
        if not 0 < v <= _MAX_SQUARE_M:
            raise ValueError(f"board spec {spec!r}: {name} size {v:g} m is implausible; give metres "
                             f"(25 mm is 0.025)")
        lengths.append(v)
    if kind == "checker":
        if min(a, b) < 2:
            raise ValueError(f"board spec {spec!r}: a chessboard needs at least 2×2 inner corners")
        return Board("checker", (a, b), lengths[0])
    if min(a, b) < 2:
        raise ValueError(f"board spec {spec!r}: a ChArUco board needs at least 2×2 squares")
    square_m, marker_m = lengths
    if marker_m >= square_m:
        raise ValueError(f"board spec {spec!r}: the marker ({marker_m:g} m) must be smaller than the "
                         f"square ({square_m:g} m)")
    name = parts[4].upper()
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        known = ", ".join(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n == n.upper())
        raise ValueError(f"board spec {spec!r}: unknown dictionary {parts[4]!r}; one of {known}")
    board = Board("charuco", (a, b), square_m, marker_m, name, legacy)
    n_markers = (a * b) // 2
    n_dict = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0]
    if n_markers > n_dict:
        raise ValueError(f"board spec {spec!r}: {n_markers} markers needed, {name} has only {n_dict}")
    return board


@lru_cache(maxsize=32)
def _charuco(spec: str) -> cv2.aruco.CharucoBoard:
    b = parse_board(spec)
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, b.dictionary))
    cb = cv2.aruco.CharucoBoard(b.size, b.square_m, b.marker_m, d)
    cb.setLegacyPattern(b.legacy)
    return cb


@lru_cache(maxsize=32)
def _charuco_detector(spec: str, legacy: bool | None = None) -> cv2.aruco.CharucoDetector:
    board = _charuco(spec)
    if legacy is not None and legacy != board.getLegacyPattern():
        b = parse_board(spec)
        board = cv2.aruco.CharucoBoard(b.size, b.square_m, b.marker_m, board.getDictionary())
        board.setLegacyPattern(legacy)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMinAccuracy = 0.01     # default 0.1 px stops the corner refinement early
    params.cornerRefinementMaxIterations = 100
    return cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), params)


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    elif image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    elif image.ndim != 2:
        raise ValueError(f"detect: expected a grey (H, W) or BGR (H, W, 3) image, got shape {image.shape}")
    if image.dtype != np.uint8:
        if image.dtype == np.uint16:
            image = (image >> 8).astype(np.uint8)
        elif np.issubdtype(image.dtype, np.floating):
            image = np.clip(image * (255.0 if image.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        else:
            raise ValueError(f"detect: unsupported image dtype {image.dtype}")
    return np.ascontiguousarray(image)


def detect(board: Board, image: np.ndarray, *, subpix_half_window_px: int | None = None) -> Detection | None:
    """Find ``board`` in ``image`` (grey (H, W) or BGR (H, W, 3), uint8) and refine its corners.

    Chessboard: ``findChessboardCorners`` then ``cornerSubPix`` with a half window of
    ``subpix_half_window_px`` (default: a quarter of the smallest corner spacing, 2–11 px; a
    window reaching the neighbouring corners biases them — OpenCV's tutorial value 11 on the
    640×480 sample images doubles the calibration RMS), then the ids normalised to the board's
    physical corners (:func:`_normalise_chessboard`). Returns None when the board is not found.

    ChArUco: ``CharucoDetector.detectBoard`` (its own sub-pixel refinement, windows bounded by
    the markers). Returns None when no corner is found; raises ``ValueError`` when markers are
    found but the board layout does not match (legacy pattern), naming the spec to use.
    """
    gray = _gray(image)
    h, w = gray.shape
    if board.kind == "checker":
        return _detect_checker(board, gray, subpix_half_window_px)
    corners, ids, _, marker_ids = _charuco_detector(board.spec).detectBoard(gray)
    if corners is None or ids is None or len(ids) == 0:
        if marker_ids is not None and len(marker_ids) >= 4 and board.squares[1] % 2 == 0:
            other, _, _, _ = _charuco_detector(board.spec, not board.legacy).detectBoard(gray)
            if other is not None and len(other) > 0:
                alt = Board(board.kind, board.size, board.square_m, board.marker_m, board.dictionary,
                            not board.legacy)
                raise ValueError(f"{len(marker_ids)} markers found but no corners with {board.spec}; "
                                 f"the board matches {alt.spec} (OpenCV < 4.6 printed the legacy "
                                 f"pattern for boards with an even number of rows)")
        return None
    return Detection(np.asarray(corners, np.float64).reshape(-1, 2), np.asarray(ids, np.int64).ravel(), (w, h))


def _detect_checker(board: Board, gray: np.ndarray, half_window: int | None) -> Detection | None:
    h, w = gray.shape
    cols, rows = board.corner_grid
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    scale = 1.0
    search = gray
    if max(w, h) > _BIG_IMAGE_PX:
        scale = _BIG_IMAGE_PX / 2 / max(w, h)
        search = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    found, corners = cv2.findChessboardCorners(search, (cols, rows), flags=flags)
    if not found and scale != 1.0:
        scale, found, corners = 1.0, *cv2.findChessboardCorners(gray, (cols, rows), flags=flags)
    if not found:
        return None
    corners = corners.reshape(-1, 2).astype(np.float64)
    if scale != 1.0:
        corners = (corners + 0.5) / scale - 0.5        # pixel centres at integers in both images
    grid = corners.reshape(rows, cols, 2)
    spacing = min(np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
                  np.linalg.norm(np.diff(grid, axis=0), axis=2).min())
    if half_window is None:
        half_window = int(np.clip(spacing // 4, 2, 11))
    refined = cv2.cornerSubPix(gray, corners.astype(np.float32).reshape(-1, 1, 2), (half_window, half_window),
                               (-1, -1), _SUBPIX_CRITERIA).reshape(-1, 2).astype(np.float64)
    grid, known = _normalise_chessboard(board, gray, refined.reshape(rows, cols, 2))
    return Detection(grid.reshape(-1, 2), np.arange(cols * rows, dtype=np.int64), (w, h), known)


def _normalise_chessboard(board: Board, gray: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, bool]:
    """Reorder a detected (rows, cols, 2) corner grid so that id k is always the same physical
    corner: the board is seen from its printed side, so its x (along a row) and y (down a
    column) axes must keep their handedness in the image; and the squares whose top-left corner
    has even i + j must be the dark ones (the top-left square is black). The first fixes a
    mirrored order, the second a half turn (undecidable on a symmetric board: then the order
    whose first corner is higher in the image is kept, as OpenCV does for even×even boards).
    """
    def handed(g):
        a, b = g[0, -1] - g[0, 0], g[-1, 0] - g[0, 0]
        return a[0] * b[1] - a[1] * b[0]

    if handed(grid) < 0:
        grid = grid[:, ::-1]
    if board.is_symmetric:
        if grid[-1, -1, 1] < grid[0, 0, 1]:
            grid = grid[::-1, ::-1]
        return grid, False
    # Mean brightness in the middle of each inner square (between four detected corners).
    q = 0.5 * (grid[:-1, :-1] + grid[1:, 1:])            # centres of the inner squares
    offs = np.array([[0, 0], [0.15, 0], [-0.15, 0], [0, 0.15], [0, -0.15]])
    diag1, diag2 = grid[1:, 1:] - grid[:-1, :-1], grid[:-1, 1:] - grid[1:, :-1]
    pts = [q + o[0] * diag1 + o[1] * diag2 for o in offs]
    vals = np.mean([cv2.remap(gray.astype(np.float32), p[..., 0].astype(np.float32),
                              p[..., 1].astype(np.float32), cv2.INTER_LINEAR) for p in pts], axis=0)
    jj, ii = np.indices(vals.shape)
    # inner square (i, j) is board square (i + 1, j + 1): black when i + j is even
    even = vals[(ii + jj) % 2 == 0].mean()
    odd = vals[(ii + jj) % 2 == 1].mean()
    if even > odd:
        grid = grid[::-1, ::-1]
    return grid, True


# --- printable boards -------------------------------------------------------------------------

def render_board(spec: str | Board, dpi: float = 300) -> tuple[np.ndarray, tuple[float, float]]:
    """A printable image of the board: grey uint8 (H, W) at ``dpi`` with a white margin of one
    square (chessboard) or half a square (ChArUco), and its printed size (width_mm, height_mm).

    Squares are a whole number of pixels, so the printed square is
    ``round(square_m · dpi / 0.0254) / dpi · 25.4`` mm — :func:`write_board` reports it.
    """
    board = parse_board(spec) if isinstance(spec, str) else spec
    if not dpi > 0:
        raise ValueError(f"dpi must be positive, got {dpi}")
    sq_px = int(round(board.square_m / 0.0254 * dpi))
    if sq_px < 8:
        raise ValueError(f"{board.spec} at {dpi:g} dpi gives {sq_px} px squares; raise --dpi")
    sx, sy = board.squares
    if board.kind == "checker":
        margin = sq_px
        img = np.full((sy * sq_px + 2 * margin, sx * sq_px + 2 * margin), 255, np.uint8)
        for j in range(sy):
            for i in range(sx):
                if (i + j) % 2 == 0:
                    y0, x0 = margin + j * sq_px, margin + i * sq_px
                    img[y0:y0 + sq_px, x0:x0 + sq_px] = 0
    else:
        margin = sq_px // 2
        size = (sx * sq_px + 2 * margin, sy * sq_px + 2 * margin)
        img = _charuco(board.spec).generateImage(size, marginSize=margin, borderBits=1)
    h, w = img.shape
    return img, (w / dpi * 25.4, h / dpi * 25.4)


def _png_with_dpi(image: np.ndarray, dpi: float) -> bytes:
    """PNG bytes with a pHYs chunk, so that printing at "actual size" gives the board's size."""
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError("PNG encoding failed")
    data = buf.tobytes()
    ppm = int(round(dpi / 0.0254))
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    end_ihdr = 8 + 8 + 13 + 4                          # signature, IHDR length+type, data, crc
    return data[:end_ihdr] + chunk + data[end_ihdr:]


def add_board_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``board SPEC --out PNG --dpi N`` to a sub-command parser set; handler: :func:`calibrate.cli.board_command`."""
    p = subparsers.add_parser("board", help="write a printable calibration board (PNG at a given dpi)",
                              description="Render the board named by SPEC (checker:COLSxROWS:SQUARE_M or "
                                          "charuco:SQXxSQY:SQUARE_M:MARKER_M:DICT) as a PNG that prints "
                                          "at its true size at --dpi, and print that size.")
    p.add_argument("spec", help="board spec, e.g. charuco:5x7:0.04:0.02:DICT_6X6_250")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--dpi", type=float, default=300.0, help="printer resolution (default 300)")
    return p


@dataclass(frozen=True)
class BoardPrint:
    """A board written as a PNG by :func:`write_board`: where, and the size it prints at."""
    path: Path
    board: Board
    size_px: tuple[int, int]
    dpi: float
    size_mm: tuple[float, float]
    square_mm: float
    """The printed square: a whole number of pixels at ``dpi``."""

    def format(self) -> str:
        """The two lines ``station-calibrate board`` prints."""
        b = self.board
        line = (f"{self.path}: {b.spec}, {self.size_px[0]}×{self.size_px[1]} px at {self.dpi:g} dpi = "
                f"{self.size_mm[0]:.1f} × {self.size_mm[1]:.1f} mm; square {self.square_mm:.3f} mm "
                f"(nominal {b.square_m * 1000:g} mm)")
        if b.kind == "charuco":
            line += f", marker ≈ {b.marker_m / b.square_m * self.square_mm:.2f} mm"
        return line + "\nprint at 100 % (actual size), then measure a square and use that size in the spec"


def write_board(spec: str, out, dpi: float = 300.0) -> BoardPrint:
    """``station-calibrate board SPEC --out board.png --dpi 300``'s work: the board as a PNG that
    carries its print resolution."""
    board = parse_board(spec)
    img, size_mm = render_board(board, dpi)
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"--out {out}: write a .png (it carries the print resolution)")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(_png_with_dpi(img, dpi))
    sq_mm = round(board.square_m / 0.0254 * dpi) / dpi * 25.4
    return BoardPrint(out, board, (img.shape[1], img.shape[0]), dpi, size_mm, sq_mm)
