"""What the ``station-process`` command modules share (:mod:`process.cli` and
:mod:`process.metrics.cli`): comma-separated option values and the session a sub-command names.
Its own module so that the two command modules need not import each other."""
from __future__ import annotations

from .scene import ProcessError

__all__ = ["numbers", "open_from_args"]


def numbers(spec: str, what: str, kind=int) -> tuple:
    """``"5,15,25"`` → (5, 15, 25); a one-line error naming the option otherwise."""
    try:
        return tuple(kind(s) for s in spec.split(",") if s.strip())
    except ValueError:
        raise ProcessError(f"{what} {spec!r}: comma-separated numbers expected") from None


def open_from_args(args):
    """The session of a sub-command's arguments (the metrics ones have fewer options)."""
    from .run import check_scene
    from .scene import open_scene
    scene = open_scene(args.session, calibration=getattr(args, "calibration", None),
                       camera_pose=getattr(args, "camera_pose", None), scene=getattr(args, "scene", None),
                       depth_bias=not getattr(args, "no_depth_bias", False))
    check_scene(scene)
    return scene
