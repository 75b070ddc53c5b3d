"""The synthetic ``lab``: a room of the paper's scale with furniture, AprilTags on the walls,
moving actors and (for calibration sequences) a board carried through the volume.

World frame: metres, origin on the floor at the room's centre, x along the 6.6 m width, y along
the 8.5 m length, z up.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from geometry.mesh import Mesh, Texture, concatenate

from . import textures as tx
from .mesh import box, quad, uv_sphere

__all__ = ["Tag", "Actor", "Board", "LabScene", "build_lab", "ROOM_SIZE_M", "CAPTURE_CENTER_M"]

ROOM_SIZE_M = (6.6, 8.5, 3.0)
CAPTURE_CENTER_M = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Tag:
    id: int
    size_m: float                 # edge of the black square
    corners_world: np.ndarray     # (4, 3) black-square corners, the AprilTag library's order


@dataclass
class Actor:
    """A walking proxy: box torso and limbs, sphere head; or a rigid cart (``rigid=True``)."""
    center_m: np.ndarray
    radius_m: float
    speed_mps: float
    phase_rad: float
    texture: Texture
    skin: Texture
    rigid: bool = False

    def mesh_at(self, t_s: float) -> Mesh:
        ang = self.phase_rad + self.speed_mps * t_s / self.radius_m
        pos = self.center_m + self.radius_m * np.array([np.cos(ang), np.sin(ang), 0.0])
        heading = ang + np.pi / 2          # tangent of the circle
        Rz = Rotation.from_euler("z", heading).as_matrix()
        if self.rigid:
            return box(pos + [0, 0, 0.45], [0.9, 0.6, 0.9], self.texture, Rz)
        swing = 0.45 * np.sin(2 * np.pi * 0.9 * t_s + self.phase_rad)
        parts = [box(pos + Rz @ [0, 0, 1.2], [0.25, 0.42, 0.6], self.texture, Rz),
                 uv_sphere(pos + [0, 0, 1.65], 0.11, self.skin)]
        for side, s in ((-1, 1), (1, -1)):
            for pivot_z, length, width, amp, tex in ((0.9, 0.88, 0.15, swing * s, self.texture),
                                                     (1.47, 0.65, 0.1, -swing * s * 0.8, self.skin)):
                lateral = 0.11 if pivot_z < 1 else 0.27
                Rl = Rz @ Rotation.from_euler("y", amp).as_matrix()
                pivot = pos + Rz @ [0, side * lateral, pivot_z]
                parts.append(box(pivot + Rl @ [0, 0, -length / 2], [width, width, length], tex, Rl))
        return concatenate(parts)


@dataclass(frozen=True)
class Board:
    """A calibration board: its pattern spans [0, width] × [0, height] in board x (right) and
    y (down); board z points into the board, away from whoever reads it (OpenCV's convention)."""
    spec: str
    texture: Texture
    margin_m: float
    pattern_size_m: tuple[float, float]

    def mesh_at(self, board_to_world: np.ndarray) -> Mesh:
        w, h = self.pattern_size_m
        m = self.margin_m
        front = quad([-m, -m, 0], [w + 2 * m, 0, 0], [0, h + 2 * m, 0], self.texture)
        back = quad([-m, -m, 0.012], [0, h + 2 * m, 0], [w + 2 * m, 0, 0], tx.plain((90, 90, 95)))
        return concatenate([front, back]).transformed(board_to_world)


@dataclass
class LabScene:
    seed: int
    static: Mesh
    tags: list[Tag]
    actors: list[Actor]
    lights_world: np.ndarray
    boards: dict[str, Board] = field(default_factory=dict)

    def mesh_at(self, t_s: float, *, actors: bool = True, board: str | None = None,
                board_to_world: np.ndarray | None = None) -> Mesh:
        parts = [self.static]
        if actors:
            parts += [a.mesh_at(t_s) for a in self.actors]
        if board is not None:
            parts.append(self.boards[board].mesh_at(board_to_world))
        return concatenate(parts)


def _wall_tag(tag_id, size_m, center, right, down) -> tuple[Mesh, Tag]:
    """A tag on paper centred at ``center``, its image x along ``right``, y along ``down``."""
    texture = tx.apriltag(tag_id, size_m)
    paper = size_m * 10 / 8
    right, down = np.asarray(right, float), np.asarray(down, float)
    origin = np.asarray(center, float) - paper / 2 * (right + down)
    normal = np.cross(down, right)
    mesh = quad(origin + 0.002 * normal, paper * right, paper * down, texture)
    h = size_m / 2
    c = np.asarray(center, float) + 0.002 * normal
    # The order pupil-apriltags reports for this texture seen upright: top-right, top-left,
    # bottom-left, bottom-right in image axes (tests check it on renders).
    corners = np.array([c + h * right - h * down, c - h * right - h * down,
                        c - h * right + h * down, c + h * right + h * down])
    return mesh, Tag(tag_id, size_m, corners)


def build_lab(seed: int = 0, *, n_actors: int | None = None, tag_size_m: float = 0.3) -> LabScene:
    """The lab scene for a seed: same seed, same scene, to the byte."""
    rng = np.random.default_rng(seed)
    W, L, H = ROOM_SIZE_M
    x0, x1, y0, y1 = -W / 2, W / 2, -L / 2, L / 2
    floor = tx.wood_floor(rng, W, L)
    parts = [
        quad([x0, y1, 0], [W, 0, 0], [0, -L, 0], floor, subdiv=8),                  # floor, faces up
        quad([x0, y0, H], [W, 0, 0], [0, L, 0], tx.fabric(rng, W, L, (225, 225, 222), texel_m=0.02,
                                                          contrast=4, name="ceiling")),
    ]
    walls = [  # (a top corner, the direction along the wall from it, the wall's length)
        ([x0, y0, H], np.array([1.0, 0, 0]), W),     # south wall, y = y0
        ([x1, y1, H], np.array([-1.0, 0, 0]), W),    # north wall
        ([x0, y1, H], np.array([0, -1.0, 0]), L),    # west wall
        ([x1, y0, H], np.array([0, 1.0, 0]), L),     # east wall
    ]
    down = np.array([0, 0, -1.0])
    tags, tag_id = [], 0
    for origin, right, length in walls:
        # Seen from inside the room, image-right runs opposite to ``right``.
        origin = np.asarray(origin, float)
        r = -right
        o = origin + length * right
        parts.append(quad(o, length * r, H * down, tx.plaster_wall(rng, length, H), subdiv=4))
        for frac in (0.3, 0.7):
            centre = o + frac * length * r + (H - rng.uniform(1.3, 1.8)) * down
            m, tag = _wall_tag(tag_id, tag_size_m, centre, r, down)
            parts.append(m)
            tags.append(tag)
            tag_id += 1
    wood = tx.fabric(rng, 1.0, 1.0, (120, 85, 55), name="table_wood")
    parts += [
        box([2.4, 1.0, 0.73], [0.8, 1.6, 0.04], wood),                                # table top
        *[box([2.4 + dx, 1.0 + dy, 0.355], [0.05, 0.05, 0.71], wood)
          for dx in (-0.35, 0.35) for dy in (-0.75, 0.75)],
        box([-2.9, -1.5, 0.9], [0.4, 1.2, 1.8], tx.fabric(rng, 1.2, 1.8, (200, 190, 160), name="shelf")),
        box([-2.7, 2.2, 0.4], [0.9, 2.0, 0.8], tx.fabric(rng, 2.0, 0.8, (60, 90, 140), name="couch")),
        box([2.8, -2.8, 0.5], [0.6, 0.6, 1.0], tx.plain((8, 8, 9), name="black_cabinet")),  # no depth
        box([1.2, 3.6, 0.25], [0.5, 0.5, 0.5], tx.fabric(rng, 0.5, 0.5, (170, 90, 60), name="crate")),
        uv_sphere([1.2, 3.6, 0.75], 0.25, tx.fabric(rng, 1.6, 0.8, (50, 130, 60), name="plant")),
    ]
    static = concatenate(parts)
    n = int(rng.integers(1, 5)) if n_actors is None else int(n_actors)
    palette = [(180, 40, 40), (40, 90, 170), (60, 140, 70), (200, 160, 40)]
    actors = []
    for i in range(n):
        actors.append(Actor(center_m=np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.8, 0.8), 0.0]),
                            radius_m=float(rng.uniform(0.5, 1.3)), speed_mps=float(rng.uniform(0.4, 1.0)),
                            phase_rad=float(rng.uniform(0, 2 * np.pi)),
                            texture=tx.fabric(rng, 1.0, 1.0, palette[i % 4], name=f"actor{i}"),
                            skin=tx.fabric(rng, 0.5, 0.5, (215, 170, 140), contrast=8, name=f"skin{i}"),
                            rigid=(i == 3)))
    lights = np.array([[sx * 1.6, sy * 2.1, 2.9] for sx in (-1, 1) for sy in (-1, 1)])
    return LabScene(seed, static, tags, actors, lights, _boards())


#: The boards the calibration sequences carry (specs as calibrate's targets parse them).
CHARUCO_SPEC = "charuco:7x5:0.15:0.11:DICT_5X5_100"     # 1.05 × 0.75 m: an A0 board, seen from 4–5 m
CHECKER_SPEC = "checker:9x6:0.08"


def _boards(margin_squares: float = 0.5) -> dict[str, Board]:
    # The texture's white margin and the board mesh's margin must be the same length.
    return {
        "charuco": Board(CHARUCO_SPEC, tx.charuco_board(7, 5, 0.15, 0.11, "DICT_5X5_100", margin_squares=margin_squares),
                         margin_squares * 0.15, (7 * 0.15, 5 * 0.15)),
        "checker": Board(CHECKER_SPEC, tx.checker_board(9, 6, 0.08, margin_squares=margin_squares),
                         margin_squares * 0.08, (10 * 0.08, 7 * 0.08)),
    }
