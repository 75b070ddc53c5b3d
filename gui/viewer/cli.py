"""``station-view``: a session, its processed outputs and its alignment in the browser."""
from __future__ import annotations

import argparse
import sys
import threading

from capture.cliutil import run

from .frames import DEFAULT_POINT_BUDGET
from .sources import KINDS


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="station-view",
        description="Serve a session in the browser (viser): the cameras as frustums with their colour images, "
                    "the frame's fused cloud, mesh or splats, the pose variants (look through any of them), the "
                    "photogrammetry mesh and AprilTags of an alignment, and a timeline that plays the take at its "
                    "frame rate. PATH: a session, a `station-process run` output, a `station-align` output; give "
                    "several to combine them (e.g. the processed output and the alignment).")
    p.add_argument("paths", nargs="+", metavar="PATH")
    p.add_argument("--port", type=int, default=8080, help="port to serve on (default 8080; an error if it is in use)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1, this machine only; 0.0.0.0 for the network)")
    p.add_argument("--frames", default=None, metavar="A-B", help="frames to play, e.g. 1-100 or 1,5,9 (default all)")
    p.add_argument("--kind", choices=KINDS, default=None,
                   help="what to draw per frame (default ptcl: the processed clouds, or clouds fused from rgbd/ "
                        "when the session was not processed)")
    p.add_argument("--point-budget", type=int, default=DEFAULT_POINT_BUDGET,
                   help=f"points (or splats) sent per frame at most (default {DEFAULT_POINT_BUDGET})")
    p.add_argument("--look-through", default=None, metavar="VIEW",
                   help="open the browser's view through this camera or pose variant (e.g. cam0, cam1:up)")
    p.add_argument("--calibration", default=None,
                   help="calibration.json whose poses place the cameras (default: what PATH records)")
    p.add_argument("--camera-pose", default=None, metavar="DIR",
                   help="a camera_pose folder for the poses (published scenes keep it beside the scenes)")
    p.add_argument("--show-views", default=None, metavar="SET",
                   help="draw a pose variant set's frustums from the start (original, shifted, interpolated, random)")
    p.add_argument("--no-images", action="store_true",
                   help="no colour images in the frustums (decoding them is most of a frame's load)")
    p.add_argument("--play", action="store_true", help="start playing")
    p.add_argument("--control", choices=["stdin"], default=None,
                   help="also take commands on stdin, one a line: 'frame N', 'step [K]', 'play', 'pause', 'quit'; "
                        "each is answered 'shown N' once drawn (scripts and tests)")
    p.set_defaults(command="view")
    return p


def _view(args: argparse.Namespace) -> int:
    from process.scene import parse_frames
    from .server import Viewer
    from .sources import ViewerError, open_target
    if args.point_budget < 1:
        raise ViewerError(f"--point-budget {args.point_budget}: must be ≥ 1")
    target = open_target(args.paths, kind=args.kind, calibration=args.calibration, camera_pose=args.camera_pose)
    try:
        target.frames = parse_frames(args.frames, target.frames)
    except ValueError as e:
        raise ViewerError(f"{args.paths[0]}: {e}") from None
    kind = args.kind or "ptcl"
    viewer = Viewer(target, kind=kind, host=args.host, port=args.port, point_budget=args.point_budget,
                    look_through=args.look_through, show_views=args.show_views,
                    images=not args.no_images)
    if args.look_through is not None:
        viewer._named_pose(args.look_through)       # a bad name is an error before anything starts
    viewer.start()
    f = target.frames
    print(f"station-view: {viewer.url} — {target.label}: {len(target.cameras)} cameras, {len(f)} frames "
          f"{f[0]}–{f[-1]} at {target.fps:g} fps, {kind} ({target.kinds[kind]})", flush=True)
    for note in target.notes:
        print(f"station-view: {note}", file=sys.stderr, flush=True)
    if args.play:
        viewer.toggle_play()
    done = threading.Event()
    if args.control == "stdin":
        threading.Thread(target=_control, args=(viewer, done), name="viewer-control", daemon=True).start()
    try:
        while not done.wait(0.5):
            pass
    finally:
        viewer.close()
    return 0


def _control(viewer, done: threading.Event) -> None:
    print(f"shown {viewer.shown.frame}", flush=True)
    for line in sys.stdin:
        words = line.split()
        try:
            if not words:
                continue
            if words[0] == "quit":
                break
            if words[0] == "frame":
                c = viewer.show_index(viewer.timeline.frames.index(int(words[1])))
            elif words[0] == "step":
                c = viewer.step(int(words[1]) if len(words) > 1 else 1)
            elif words[0] in ("play", "pause"):
                if viewer.timeline.playing != (words[0] == "play"):
                    viewer.toggle_play()
                c = viewer.shown.content
            else:
                print(f"error: unknown command {words[0]!r}", flush=True)
                continue
        except (ValueError, IndexError) as e:
            print(f"error: {line.strip()!r}: {e}", flush=True)
            continue
        missing = ",".join(sorted(c.missing))
        print(f"shown {c.n}" + (f" missing {missing}" if missing else ""), flush=True)
    done.set()


def main(argv: list[str] | None = None) -> int:
    return run(_parser(), argv, {"view": _view})


if __name__ == "__main__":
    sys.exit(main())
