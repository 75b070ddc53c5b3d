"""``station-align``: AprilTag detection, and the rig's world aligned to the photogrammetry
mesh (parses and delegates)."""
from __future__ import annotations

import argparse
import sys

from capture.cliutil import run


def _detector_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("detector (pupil-apriltags' own options)")
    g.add_argument("--family", default="tag36h11")
    g.add_argument("--quad-decimate", type=float, default=1.0, metavar="F",
                   help="detect quads on an image decimated by F (faster, less accurate; default 1)")
    g.add_argument("--quad-sigma", type=float, default=0.0, metavar="S", help="Gaussian blur before quads")
    g.add_argument("--refine-edges", action=argparse.BooleanOptionalAction, default=True,
                   help="snap quad edges to the strongest gradients (default on)")
    g.add_argument("--decode-sharpening", type=float, default=0.25)
    g.add_argument("--threads", type=int, default=1)


def _detector_config(args):
    from .tags import DetectorConfig
    return DetectorConfig(family=args.family, quad_decimate=args.quad_decimate, quad_sigma=args.quad_sigma,
                          refine_edges=args.refine_edges, decode_sharpening=args.decode_sharpening,
                          threads=args.threads)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="station-align",
                                description="Align the rig's world frame to the photogrammetry mesh with AprilTags.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    d = sub.add_parser("detect", help="detect AprilTags in images, write tags.json",
                       description="Detections per image: id, 4 corners (detector's order and pixel convention), "
                                   "decision margin, hamming; with --intrinsics and --tag-size also the pose.")
    d.add_argument("--images", nargs="+", required=True, metavar="GLOB")
    _detector_args(d)
    d.add_argument("--intrinsics", default=None, metavar="JSON",
                   help="the images' intrinsics (station-calibrate intrinsics output; undistorted images "
                        "use K_optimal if present)")
    d.add_argument("--tag-size", type=float, default=None, metavar="M", help="black square's side, metres")
    d.add_argument("--out", required=True)
    a = sub.add_parser("apriltag", help="align a calibrated session to a textured mesh",
                       description="Tags in the session (registered depth and/or PnP) and on the mesh (--tags, or "
                                   "found on its texture), a RANSAC similarity, ICP. Writes DIR/align.json, "
                                   "DIR/calibration.json and camera_pose/ in the mesh's frame (metres), the mesh "
                                   "scaled to metres, overlay PNGs.")
    a.add_argument("session")
    a.add_argument("--mesh", required=True, help="the photogrammetry OBJ")
    a.add_argument("--tags", default=None, help="tag positions on the mesh (JSON); default: found on the mesh")
    a.add_argument("--calibration", default=None,
                   help="the rig's calibration.json (default: SESSION/calibration.json)")
    a.add_argument("--corners", choices=("rays", "depth", "pnp", "both"), default="rays",
                   help="session tag corners triangulated from every camera that saw the tag (rays; a tag "
                        "one camera saw falls back to both), from the registered depth, PnP with the "
                        "tag size, or both")
    a.add_argument("--tag-size", type=float, default=None, metavar="M", help="black square's side, metres")
    a.add_argument("--no-scale", action="store_true", help="the mesh is metric: solve rotation and translation only")
    a.add_argument("--no-icp", action="store_true", help="skip the ICP refinement")
    a.add_argument("--frames", type=int, default=8, help="frames per camera to detect tags in")
    a.add_argument("--no-overlays", action="store_true")
    _detector_args(a)
    a.add_argument("--out", required=True)
    return p


def _detect(args):
    from .tags import detect_images
    found = detect_images(args.images, args.out, _detector_config(args), intrinsics=args.intrinsics,
                          tag_size_m=args.tag_size)
    print(found.format())
    return 0


def _apriltag(args):
    from pathlib import Path

    from tqdm import tqdm

    from calibrate.calibration import CALIBRATION_NAME

    from .apriltag import AlignConfig, align_session, format_result, write_alignment
    session = Path(args.session)
    calibration = Path(args.calibration) if args.calibration else session / CALIBRATION_NAME
    if not calibration.exists():
        raise ValueError(f"{calibration}: no calibration (run station-calibrate rig, or pass --calibration)")
    cfg = AlignConfig(corners=args.corners, tag_size_m=args.tag_size, with_scale=not args.no_scale,
                      icp=not args.no_icp, frames=args.frames, detector=_detector_config(args))
    bars: dict[str, tqdm] = {}

    def progress(stage, done, total):
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(total=total, desc=stage, unit="view", leave=False)
        bar.update(done - bar.n)
        if done == total:
            bar.close()

    result = align_session(session, args.mesh, calibration, tags_file=args.tags, config=cfg, progress=progress)
    written = write_alignment(result, args.out, session_path=session, mesh_path=args.mesh,
                              calibration=calibration, overlays=not args.no_overlays)
    print(format_result(result))
    print(f"wrote {written['align']}, {written['calibration']}, {written['mesh']}, "
          f"{len(written['overlays'])} overlays, {written['plot']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(_parser(), argv, {"detect": _detect, "apriltag": _apriltag})


if __name__ == "__main__":
    sys.exit(main())
