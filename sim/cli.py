"""``station-sim``: the synthetic world's command line (parses and delegates)."""
from __future__ import annotations

import argparse
import json
import sys

from capture.cliutil import run


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="station-sim", description="Synthetic ground-truth sessions and the replay rig.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    m = sub.add_parser("make", help="write a synthetic session with its ground truth",
                       description="Render a synthetic session (raw Kinect-like spool, dataset layout, "
                                   "session.json, frames.jsonl) plus ground_truth/. Same seed, same bytes.")
    m.add_argument("out", help="output directory (must not exist, or be empty)")
    m.add_argument("--scene", default="lab", choices=["lab"])
    m.add_argument("--sequence", default="capture", choices=["capture", "charuco", "checker"],
                   help="capture: actors move through the room; charuco/checker: a board is carried "
                        "through the volume and held close to each camera")
    m.add_argument("--frames", type=int, default=10, help="number of framesets (default 10)")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--actors", type=int, default=None, help="number of actors, 0–4 (default: from the seed, 1–4)")
    m.add_argument("--factory-error", default="typical", choices=["none", "typical", "bad"],
                   help="how far each unit's reported factory calibration is from its true lenses and "
                        "depth→colour: typical ≈ σ 0.2 %% focal, 1.5 px principal point, 0.1° / 2 mm "
                        "depth→colour; bad: one unit 0.6 %% focal and 0.5° / 1 cm (default typical)")
    m.add_argument("--ir", action=argparse.BooleanOptionalAction, default=None,
                   help="spool the depth camera's IR image of every frame (default: on for charuco/checker, "
                        "which are calibration takes; off for capture)")
    m.add_argument("--bump", action="append", default=[], metavar="CAM:DEGdeg:MMmm@N",
                   help="knock a camera: from frameset N on it is turned by DEG and its centre moved by MM "
                        "(directions drawn from the seed; the truth goes to ground_truth/bumps.json only); "
                        "repeatable, e.g. --bump cam2:0.5deg:10mm@40")
    m.add_argument("--scale", type=float, default=1.0,
                   help="render every sensor at this fraction of the Kinect's resolution (default 1; "
                        "0.25 for quick tests)")
    m.add_argument("--workers", type=int, default=None, help="parallel render processes (default: all cores)")
    m.add_argument("--quiet", action="store_true", help="no progress bar")
    r = sub.add_parser("replay", help="play a session through the rig interface and report what the rig saw",
                       description="Replay a session (ours or a published SceneHub4D scene) through the Rig "
                                   "interface with daisy-chain timestamps and optional faults; prints a JSON report.")
    r.add_argument("session")
    r.add_argument("--realtime", action="store_true", help="pace to the frame rate")
    r.add_argument("--speed", type=float, default=1.0, help="with --realtime: speed factor")
    r.add_argument("--drift-ppm", type=float, nargs="+", default=None, help="clock drift per camera, ppm")
    r.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="drop:CAM:N[,N…] | stall:CAM:START:COUNT | disconnect:CAM:AT | "
                        "jump:CAM:AT:USEC | corrupt:CAM:N | bump:CAM:DEGdeg:MMmm@N (repeatable)")
    r.add_argument("--camera-pose", default=None, help="camera_pose folder for a published scene")
    r.add_argument("--seed", type=int, default=0)
    return p


def _make(args) -> int:
    from .bump import parse_bump
    from .make import make_session
    bumps = tuple(parse_bump(b) for b in args.bump)
    if args.actors is not None and not 0 <= args.actors <= 4:
        raise ValueError(f"--actors must be 0–4, got {args.actors}")
    res = make_session(args.out, scene=args.scene, sequence=args.sequence, frames=args.frames, seed=args.seed,
                       n_actors=args.actors, workers=args.workers, progress=not args.quiet,
                       factory_error=args.factory_error, ir=args.ir,
                       bumps=bumps, scale=args.scale)
    print(f"wrote {res.n_frames} framesets ({res.sequence}) to {res.root} in {res.seconds:.1f} s")
    return 0


def _replay(args) -> int:
    from .replay import parse_fault, replay_report
    faults = [parse_fault(s) for s in args.fault]
    report = replay_report(args.session, faults=faults, realtime=args.realtime, speed=args.speed,
                           clock_drift_ppm=args.drift_ppm, camera_pose_dir=args.camera_pose, seed=args.seed)
    json.dump(report, sys.stdout, indent=1, ensure_ascii=False)
    print()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(_parser(), argv, {"make": _make, "replay": _replay})


if __name__ == "__main__":
    sys.exit(main())
