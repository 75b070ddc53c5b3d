"""``station-calibrate``: boards, intrinsics, rig calibration and recalibration checks.

Each command parses, calls its library (which returns a record and prints nothing) and prints
what it returned; the ``*_command`` functions are the commands' bodies, callable with a
namespace of the command's options."""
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
                       description="Per camera and window of framesets, registers each camera's depth and colour "
                                   "onto its own static background (learnt in the first window; the other cameras' "
                                   "agreement is reported beside it) and reports which camera moved, at which "
                                   "frameset, by about how much. Calibration as station-process run takes it.")
    k.add_argument("session")
    k.add_argument("--calibration", default=None, help="calibration.json with the poses to check")
    k.add_argument("--camera-pose", default=None, metavar="DIR", help="a camera_pose folder")
    k.add_argument("--scene", default=None, help="which scene's camera files, when the folder has several")
    k.add_argument("--frames", default=None, help="e.g. 1-100 (default: all)")
    k.add_argument("--window", type=int, default=5, help="framesets per window (default 5)")
    k.add_argument("--step", type=int, default=1, help="check every STEP-th frameset (default 1)")
    k.add_argument("--depth-only", action="store_true",
                   help="register by depth alone: about half the time per window, but a turn undone by a "
                        "sideways shift goes unseen (docs/accuracy.md, \"Calibration health\")")
    k.add_argument("--repair", default=None, metavar="OUT",
                   help="write a calibration (OUT.json, or OUT/calibration.json) with each moved camera's "
                        "re-estimated pose valid from the frameset it moved at")
    k.add_argument("--json", action="store_true", help="print {moved: [...], cameras: {...}}")
    return p


def board_command(args) -> int:
    """``station-calibrate board SPEC --out board.png --dpi 300``."""
    from .targets import write_board
    print(write_board(args.spec, args.out, float(getattr(args, "dpi", 300.0) or 300.0)).format())
    return 0


def intrinsics_command(args) -> int:
    """``station-calibrate intrinsics --images GLOB... --board SPEC --out intr.json``."""
    from .intrinsics import MODELS, format_intrinsics, intrinsics_from_images
    models = tuple(m.strip() for m in str(getattr(args, "models", None) or ",".join(MODELS)).split(",") if m.strip())
    result = intrinsics_from_images(args.images, args.board, models=models)
    result.save(args.out)
    print(format_intrinsics(result))
    print(f"wrote {args.out}")
    return 0


def rig_command(args) -> int:
    """``station-calibrate rig``: ``args.images`` (NAME=DIR …, or one session directory),
    ``args.board`` (spec; default: the session's recorded board), ``args.intrinsics``
    (NAME=intr.json …, optional), ``args.out``; optional ``args.views``, ``args.refine_intrinsics``
    (True/False/None), ``args.scene``, ``args.session``. Progress lines print as the work goes."""
    from .rig import format_run, run_rig
    done = run_rig(getattr(args, "images", None) or [], args.out, board_spec=getattr(args, "board", None),
                   intrinsics=getattr(args, "intrinsics", None), views=getattr(args, "views", None),
                   scene=getattr(args, "scene", None), refine_intrinsics=getattr(args, "refine_intrinsics", None),
                   session=getattr(args, "session", None), say=print)
    print(format_run(done))
    return 0


def compare_command(args) -> int:
    """``station-calibrate compare OLD NEW``: ``args.old``, ``args.new``; optional
    ``args.max_rotation_deg``, ``args.max_translation_mm``, ``args.max_focal_pct`` and
    ``args.json`` (print the report as JSON). Returns 0 when every camera is within the
    thresholds, 1 otherwise."""
    import json

    from .compare import Thresholds, compare
    d = Thresholds()
    th = Thresholds(
        rotation_deg=_threshold(args, "max_rotation_deg", d.rotation_deg),
        translation_mm=_threshold(args, "max_translation_mm", d.translation_mm),
        focal_pct=_threshold(args, "max_focal_pct", d.focal_pct))
    report = compare(args.old, args.new, thresholds=th)
    if getattr(args, "json", False):
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(report.format_table())
    sys.stdout.flush()
    return 0 if report.ok else 1


def _threshold(args, name: str, default: float) -> float:
    v = getattr(args, name, None)
    if v is None:
        return default
    v = float(v)
    if not v >= 0:
        raise ValueError(f"--{name.replace('_', '-')} must be a non-negative number, got {v}")
    return v


def check_command(args) -> int:
    """``station-calibrate check SESSION``: which camera moved when; with ``--repair`` a
    calibration with each moved camera's pose valid from the frameset it moved at."""
    import json
    from pathlib import Path

    from .calibration import CALIBRATION_NAME, read_calibration, write_calibration
    from .check import CheckConfig, calibration_of_scene, check_session, format_result, repaired_calibration
    if args.window < 2 or args.step < 1:
        raise ValueError(f"--window must be ≥ 2 and --step ≥ 1 (got {args.window}, {args.step})")
    cfg = CheckConfig(window=args.window, step=args.step, use_color=not args.depth_only)
    result, sc = check_session(args.session, calibration=args.calibration, camera_pose=args.camera_pose,
                               scene=args.scene, frames=args.frames, config=cfg)
    if args.repair:
        base = read_calibration(args.calibration) if args.calibration else calibration_of_scene(sc)
        out = Path(args.repair)
        if out.suffix != ".json":
            out = out / CALIBRATION_NAME
        out.parent.mkdir(parents=True, exist_ok=True)
        write_calibration(out, repaired_calibration(base, result))
    if args.json:
        print(json.dumps(result.to_dict(), indent=1))
    else:
        print(format_result(result))
        if args.repair:
            print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(_parser(), argv, {"board": board_command, "intrinsics": intrinsics_command, "rig": rig_command,
                                 "compare": compare_command, "check": check_command})


if __name__ == "__main__":
    sys.exit(main())
