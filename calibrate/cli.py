"""``station-calibrate``: boards, intrinsics, rig calibration and recalibration checks
(parses and delegates)."""
from __future__ import annotations

import argparse
import sys

from capture.cliutil import run


def _parser() -> argparse.ArgumentParser:
    from .intrinsics import add_intrinsics_parser
    from .targets import add_board_parser
    p = argparse.ArgumentParser(prog="station-calibrate",
                                description="Camera calibration: intrinsics, rig extrinsics, recalibration checks.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    add_board_parser(sub)
    add_intrinsics_parser(sub)
    r = sub.add_parser("rig", help="calibrate the rig: intrinsics, pairwise stereo, joint refinement",
                       description="Images with the same file name in different camera folders were taken at "
                                   "the same instant (or give one session directory). Writes DIR/calibration.json, "
                                   "the SceneHub4D camera files and PNG plots.")
    r.add_argument("--images", nargs="+", required=True, metavar="CAM=DIR",
                   help="cam0=DIR cam1=DIR …, or a single session directory")
    r.add_argument("--board", default=None,
                   help="board spec, e.g. charuco:7x5:0.1:0.075:DICT_5X5_100 (default for a session: the "
                        "board it recorded)")
    r.add_argument("--intrinsics", nargs="*", default=None, metavar="CAM=JSON",
                   help="known intrinsics per camera (default: estimated from these images)")
    r.add_argument("--views", nargs="*", default=None, metavar="CAM=DIR",
                   help="single-camera views per camera (e.g. the close views taken for its intrinsics): "
                        "refined jointly with the rig views, each with its own board pose")
    r.add_argument("--out", required=True)
    r.add_argument("--scene", default=None, help="scene name for the SceneHub4D camera files")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--refine-intrinsics", dest="refine_intrinsics", action="store_true", default=None)
    g.add_argument("--fix-intrinsics", dest="refine_intrinsics", action="store_false")
    c = sub.add_parser("compare", help="drift between two calibrations; exit 1 beyond thresholds",
                       description="Per camera rotation change (deg), camera-centre change (mm) and focal change "
                                   "(%%) from OLD to NEW; exit status 1 when any exceeds its threshold.")
    c.add_argument("old")
    c.add_argument("new")
    c.add_argument("--max-rotation-deg", type=float, default=None)
    c.add_argument("--max-translation-mm", type=float, default=None)
    c.add_argument("--max-focal-pct", type=float, default=None)
    c.add_argument("--json", action="store_true")
    k = sub.add_parser("check", help="from the footage alone: did a camera move during the take?",
                       description="Per camera and window of framesets, registers each camera's depth onto its "
                                   "own static background (learnt in the first window; the other cameras' agreement "
                                   "is reported beside it) and reports which camera moved, at which frameset, by "
                                   "about how much. Calibration as station-process run takes it.")
    k.add_argument("session")
    k.add_argument("--calibration", default=None, help="calibration.json with the poses to check")
    k.add_argument("--camera-pose", default=None, metavar="DIR", help="a camera_pose folder")
    k.add_argument("--scene", default=None, help="which scene's camera files, when the folder has several")
    k.add_argument("--frames", default=None, help="e.g. 1-100 (default: all)")
    k.add_argument("--window", type=int, default=5, help="framesets per window (default 5)")
    k.add_argument("--step", type=int, default=1, help="check every STEP-th frameset (default 1)")
    k.add_argument("--repair", default=None, metavar="OUT",
                   help="write a calibration (OUT.json, or OUT/calibration.json) with each moved camera's "
                        "re-estimated pose valid from the frameset it moved at")
    k.add_argument("--json", action="store_true", help="print {moved: [...], cameras: {...}}")
    return p


def _board(args):
    from .targets import board_command
    return board_command(args)


def _intrinsics(args):
    from .intrinsics import intrinsics_command
    return intrinsics_command(args)


def _rig(args):
    from .rig import rig_command
    return rig_command(args)


def _compare(args):
    from .compare import compare_command
    return compare_command(args)


def _check(args):
    from .check import check_command
    if args.window < 2 or args.step < 1:
        raise ValueError(f"--window must be ≥ 2 and --step ≥ 1 (got {args.window}, {args.step})")
    return check_command(args)


def main(argv: list[str] | None = None) -> int:
    return run(_parser(), argv, {"board": _board, "intrinsics": _intrinsics, "rig": _rig, "compare": _compare,
                                 "check": _check})


if __name__ == "__main__":
    sys.exit(main())
