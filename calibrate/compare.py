"""Recalibration check: how far each camera moved between two ``calibration.json`` files.

:func:`compare` gives per camera the rotation change (deg), the camera centre's displacement
(mm) and the focal-length change (%) as a :class:`CompareReport`; ``station-calibrate compare
OLD NEW`` prints it and exits 1 when any exceeds its threshold, so a station can check drift
before each capture day.

Both calibrations are compared in one frame: when they declare the same world (``"world"``:
the camera whose frame is the world, as :func:`calibrate.rig.write_calibration` writes it) the
poses are compared as they are; otherwise (a calibration aligned to the floor later, say) both
are expressed relative to the first camera they share, which then shows no change by
construction.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from calibrate.calibration import read_calibration
from calibrate.camera import invert_pose, rotation_angle_deg

__all__ = ["CameraChange", "CompareReport", "Thresholds", "compare"]


@dataclass(frozen=True)
class Thresholds:
    """Largest change that still passes. Defaults are a few times the synthetic rig's
    calibration uncertainty (docs/accuracy.md), so a pass means "not moved"."""
    rotation_deg: float = 0.1
    translation_mm: float = 3.0
    focal_pct: float = 0.2


@dataclass
class CameraChange:
    name: str
    rotation_deg: float
    """Angle of the rotation between the old and new camera orientation."""
    translation_mm: float
    """Distance between the old and new camera centres."""
    fx_pct: float
    fy_pct: float
    principal_point_px: float
    """Distance between the old and new (cx, cy)."""
    exceeded: list[str] = field(default_factory=list)

    @property
    def focal_pct(self) -> float:
        """The larger of |fx| and |fy| change, percent."""
        return max(abs(self.fx_pct), abs(self.fy_pct))


@dataclass
class CompareReport:
    cameras: list[CameraChange]
    missing: list[str]
    """Cameras in the old calibration and not in the new (a failure)."""
    added: list[str]
    """Cameras only in the new calibration (reported, not a failure)."""
    frame: str
    """How the poses were put in one frame."""
    thresholds: Thresholds

    @property
    def ok(self) -> bool:
        return not self.missing and not any(c.exceeded for c in self.cameras)

    def __bool__(self) -> bool:
        return self.ok

    def to_dict(self) -> dict:
        return {"ok": self.ok, "frame": self.frame, "thresholds": asdict(self.thresholds),
                "missing": self.missing, "added": self.added,
                "cameras": [dict(asdict(c), focal_pct=c.focal_pct) for c in self.cameras]}

    def format_table(self) -> str:
        t = self.thresholds
        lines = [f"poses compared {self.frame}",
                 f"{'camera':8} {'rot °':>8} {'centre mm':>10} {'fx %':>8} {'fy %':>8} {'c px':>6}  verdict",
                 f"{'limit':8} {t.rotation_deg:8.3f} {t.translation_mm:10.2f} {t.focal_pct:8.3f} {t.focal_pct:8.3f}"]
        for c in self.cameras:
            verdict = "MOVED: " + ", ".join(c.exceeded) if c.exceeded else "ok"
            lines.append(f"{c.name:8} {c.rotation_deg:8.3f} {c.translation_mm:10.2f} {c.fx_pct:8.3f} "
                         f"{c.fy_pct:8.3f} {c.principal_point_px:6.2f}  {verdict}")
        for m in self.missing:
            lines.append(f"{m:8} missing from the new calibration")
        for a in self.added:
            lines.append(f"{a:8} only in the new calibration")
        lines.append("PASS" if self.ok else "FAIL: recalibrate or check the cameras that moved")
        return "\n".join(lines)


def _centre(T: np.ndarray) -> np.ndarray:
    return -T[:3, :3].T @ T[:3, 3]


def compare(old, new, *, thresholds: Thresholds | None = None) -> CompareReport:
    """Per-camera change from ``old`` to ``new`` (paths to calibration.json, their folders, or
    dicts), judged against ``thresholds``."""
    th = thresholds or Thresholds()
    a, b = read_calibration(old), read_calibration(new)
    pa, pb = a.require_poses(), b.require_poses()
    ca = {c.name: c for c in a.cameras}
    cb = {c.name: c for c in b.cameras}
    common = [n for n in ca if n in cb]
    missing = [n for n in ca if n not in cb]
    added = [n for n in cb if n not in ca]
    if not common:
        raise ValueError(f"{a.where} and {b.where} share no camera (old: {list(ca)}, new: {list(cb)})")
    if a.world is not None and a.world == b.world:
        frame = f"in the world of both ({a.world})"
        ref_a = ref_b = np.eye(4)
    else:
        ref = common[0]
        frame = f"relative to {ref} (the calibrations declare different worlds: {a.world!r}, {b.world!r})"
        ref_a = invert_pose(pa[ref])
        ref_b = invert_pose(pb[ref])
    changes = []
    for n in common:
        Ta = pa[n] @ ref_a
        Tb = pb[n] @ ref_b
        Ka, Kb = ca[n].K, cb[n].K
        sa, sb = ca[n].image_size_px, cb[n].image_size_px
        if sa is not None and sb is not None and list(sa) != list(sb):
            raise ValueError(f"{n}: image size changed from {list(sa)} to {list(sb)}; compare calibrations of "
                             "the same mode")
        rot = rotation_angle_deg(Tb[:3, :3] @ Ta[:3, :3].T)
        tr = float(np.linalg.norm(_centre(Tb) - _centre(Ta)) * 1e3)
        fx = float((Kb[0, 0] / Ka[0, 0] - 1) * 100)
        fy = float((Kb[1, 1] / Ka[1, 1] - 1) * 100)
        pp = float(np.hypot(Kb[0, 2] - Ka[0, 2], Kb[1, 2] - Ka[1, 2]))
        ch = CameraChange(n, rot, tr, fx, fy, pp)
        if rot > th.rotation_deg:
            ch.exceeded.append(f"rotation {rot:.3f}° > {th.rotation_deg}°")
        if tr > th.translation_mm:
            ch.exceeded.append(f"centre {tr:.2f} mm > {th.translation_mm} mm")
        if ch.focal_pct > th.focal_pct:
            ch.exceeded.append(f"focal {ch.focal_pct:.3f}% > {th.focal_pct}%")
        changes.append(ch)
    return CompareReport(changes, missing, added, frame, th)
