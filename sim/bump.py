"""A camera knocked during a take: from one frameset on, its unit sits at another pose.

``cam2:0.5deg:10mm@40`` turns the unit by 0.5° and moves its colour camera's centre by 10 mm
from frameset 40 on. The directions (rotation axis, translation direction) are drawn from the
session's seed and the bump's place in the list, so a spec names only sizes, as an operator
would describe a knock. Bumps of one camera compose in frameset order.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["Bump", "parse_bump", "bump_delta", "bumped_pose", "bump_truth"]

_SPEC = re.compile(r"(?P<cam>[^:@]+):(?P<deg>[-+0-9.eE]+)deg:(?P<mm>[-+0-9.eE]+)mm@(?P<at>\d+)")


@dataclass(frozen=True)
class Bump:
    """``camera``'s world→camera pose changes by ``rotation_deg`` and its centre moves by
    ``translation_mm`` from frameset ``frameset`` (1-based, as the sim numbers frames) on."""
    camera: str
    rotation_deg: float
    translation_mm: float
    frameset: int

    def __post_init__(self):
        if self.rotation_deg < 0 or self.translation_mm < 0:
            raise ValueError(f"bump {self.spec}: sizes must be ≥ 0")
        if self.frameset < 1:
            raise ValueError(f"bump {self.spec}: framesets are numbered from 1")

    @property
    def spec(self) -> str:
        return f"{self.camera}:{self.rotation_deg:g}deg:{self.translation_mm:g}mm@{self.frameset}"


def parse_bump(spec: str) -> Bump:
    """``CAM:DEGdeg:MMmm@FRAMESET`` (e.g. ``cam2:0.5deg:10mm@40``) → :class:`Bump`."""
    m = _SPEC.fullmatch(spec.strip())
    if not m:
        raise ValueError(f"bump {spec!r}: expected CAM:DEGdeg:MMmm@FRAMESET, e.g. cam2:0.5deg:10mm@40")
    return Bump(m["cam"], float(m["deg"]), float(m["mm"]), int(m["at"]))


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def bump_delta(bump: Bump, seed: int, index: int) -> np.ndarray:
    """The 4×4 ``D`` with ``world_to_camera_after = D @ world_to_camera_before``: a rotation of
    ``rotation_deg`` about a drawn axis, and a translation of ``translation_mm`` that moves the
    camera centre by exactly that much (D's translation is in the camera frame, and
    ``|C_after − C_before| = |t_D|``)."""
    rng = np.random.default_rng([seed, 4242, index])
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(_unit(rng) * np.deg2rad(bump.rotation_deg)).as_matrix()
    D[:3, 3] = _unit(rng) * bump.translation_mm * 1e-3
    return D


def bumped_pose(world_to_camera: np.ndarray, camera: str, n: int, bumps: Sequence[Bump], seed: int) -> np.ndarray:
    """``camera``'s world→camera pose at frameset ``n`` after the bumps that hit it by then."""
    T = np.asarray(world_to_camera, np.float64)
    order = sorted(range(len(bumps)), key=lambda i: bumps[i].frameset)
    for i in order:
        b = bumps[i]
        if b.camera == camera and n >= b.frameset:
            T = bump_delta(b, seed, i) @ T
    return T


def bump_truth(bumps: Sequence[Bump], seed: int, start_poses: dict[str, np.ndarray]) -> list[dict]:
    """What each bump did, for ground_truth/: the spec, the delta and the pose from then on."""
    out = []
    for i, b in enumerate(bumps):
        after = bumped_pose(start_poses[b.camera], b.camera, b.frameset, bumps, seed)
        out.append({"camera": b.camera, "frameset": b.frameset, "rotation_deg": b.rotation_deg,
                    "translation_mm": b.translation_mm, "spec": b.spec,
                    "delta_world_to_camera": bump_delta(b, seed, i).tolist(),
                    "world_to_color_after": after.tolist()})
    return out
