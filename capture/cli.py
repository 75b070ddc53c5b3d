"""``station-capture``: sessions and devices (parses and delegates)."""
from __future__ import annotations

import argparse
import json
import sys

from ._io import SessionError
from .cliutil import run


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="station-capture", description="Record and inspect capture sessions.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    i = sub.add_parser("info", help="check a session (ours or a published SceneHub4D scene) and summarise it",
                       description="Open a session, validate its files and print a JSON summary: cameras, "
                                   "frames, calibration source, journal status.")
    i.add_argument("session")
    i.add_argument("--camera-pose", default=None, help="camera_pose folder (for a published scene)")
    i.add_argument("--scene", default=None, help="which scene's camera files, when there are several")
    i.add_argument("--deep", action="store_true",
                   help="also decode every spool and rgbd/ file and check every journal camera (slow)")

    r = sub.add_parser("record", help="record a session at line rate (MJPEG colour + raw depth spool, journal)",
                       description="Record framesets from the rig into a new session: the colour camera's MJPEG "
                                   "bytes and the raw depth go to spool/, each frameset's journal line to "
                                   "frames.jsonl as it is written. Run `finalize` afterwards for the dataset layout.")
    r.add_argument("--rig", choices=["kinect", "sim"], required=True)
    r.add_argument("--source", help="--rig sim: the session to replay as live cameras (e.g. from station-sim make)")
    r.add_argument("--session", required=True, help="new session directory")
    r.add_argument("--seconds", type=float, required=True, help="planned duration")
    r.add_argument("--name", default=None, help="session name (default: the directory name)")
    r.add_argument("--scene", default="session", help="scene name for the camera_pose files")
    r.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="--rig sim: inject a fault (station-sim replay --help lists them)")
    r.add_argument("--config", help="--rig kinect: station config JSON (master serial, exposure, …)")
    r.add_argument("--ir", action="store_true",
                   help="also keep the depth camera's IR image of every frame (spool <n>_ir.npy; "
                        "calibration takes need it; --rig kinect: also on when the config says "
                        "\"ir\": true); --rig sim: the source must have IR frames")
    r.add_argument("--check-calibration", default=None, metavar="CALIBRATION",
                   help="check this calibration.json on recent framesets in the background and warn when a "
                        "camera moves (station-calibrate check does the same afterwards)")
    r.add_argument("--preview-port", type=int, default=None, metavar="PORT",
                   help="serve a live 3D preview (a low-resolution fused cloud of the newest frameset, a few "
                        "times a second) at http://HOST:PORT/; it drops preview frames, never capture frames. "
                        "Cameras are placed by --check-calibration's file, else --preview-calibration, else "
                        "(--rig sim) the source's poses")
    r.add_argument("--preview-rate", type=float, default=2.0, metavar="HZ",
                   help="preview clouds per second at most (default 2)")
    r.add_argument("--preview-host", default="127.0.0.1", help="address the preview listens on (default this machine)")
    r.add_argument("--preview-calibration", default=None, metavar="CALIBRATION",
                   help="calibration.json whose poses place the preview's cameras")
    r.add_argument("--quiet", action="store_true", help="no progress bar")

    v = sub.add_parser("recover", help="make a crashed recording consistent and finalizable",
                       description="After a crash (kill -9, power loss) during record, or a damaged journal: "
                                   "cut a partial journal line, move garbled lines to frames.jsonl.damaged, "
                                   "remove partial spool files, give back a journal line to every frameset "
                                   "whose spool files are whole, verify every journaled file, mark the "
                                   "session recorded. Idempotent.")
    v.add_argument("session")

    f = sub.add_parser("finalize", help="spool → dataset layout: decode, undistort, register depth, write PNGs",
                       description="Write the dataset-layout PNGs of every journaled camera-frame (parallel over "
                                   "all cores, resumable, byte-identical on re-runs). Re-run after a "
                                   "recalibration with --calibration: only the cameras whose calibration "
                                   "changed are re-made. The spool is kept unless --drop-spool.")
    f.add_argument("session")
    f.add_argument("--calibration", default=None, metavar="FILE",
                   help="calibration.json from `station-calibrate rig` (or its folder): register depth with its "
                        "depth lenses and depth→colour and undistort colour with its lenses instead of the "
                        "factory's; recorded in session.json, so later plain runs keep using it")
    f.add_argument("--factory", action="store_true",
                   help="go back to the factory calibration (forget the one session.json records)")
    f.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    f.add_argument("--drop-spool", action="store_true", help="remove the spool after a verified finalize")
    f.add_argument("--png-compression", type=int, default=None, help="PNG level (default: chosen by measurement)")
    f.add_argument("--quiet", action="store_true", help="no progress bar")

    m = sub.add_parser("import-mkv", help="Azure Kinect recorder MKVs (one per device) into a session",
                       description="Import MKV files made by the Azure Kinect recorder (one per device) into a "
                                   "new session: MJPEG colour kept verbatim, depth from its big-endian track, "
                                   "the factory calibration from the MKV attachment converted for the recorded "
                                   "modes; then finalize.")
    m.add_argument("files", nargs="+")
    m.add_argument("--session", required=True)
    m.add_argument("--no-finalize", action="store_true", help="stop after the spool and journal")
    m.add_argument("--quiet", action="store_true")

    u = sub.add_parser("publish", help="the session's own camera_pose/ in the published layout, one scene name",
                       description="Write SESSION/camera_pose/ as a published scene has it (intrinsics/<scene>_config."
                                   "json, extrinsics/extrinsics_<scene>.npy, cam_views/<scene>/) under the session's "
                                   "scene name: the rgbd/ images' intrinsics, the poses of --calibration (e.g. "
                                   "station-align's calibration.json) and the pose variants of --views.")
    u.add_argument("session")
    u.add_argument("--calibration", default=None, metavar="FILE",
                   help="calibration.json (or its folder) whose poses to publish (default: the poses the session "
                        "reads now); its colour lenses must be those the session was finalized with")
    u.add_argument("--views", default=None, metavar="DIR",
                   help="a station-process views output made with the same poses: its cam_views are copied "
                        "under the session's scene name")

    from .lights import add_lights_parser
    add_lights_parser(sub)
    return p


def _rig(args):
    if args.rig == "sim":
        if not args.source:
            raise SessionError("--rig sim needs --source SESSION (a session to replay, e.g. from station-sim make)")
        from sim.replay import ReplayRig, parse_fault
        from .session import open_session
        source = open_session(args.source)
        if args.ir and not any(source.spool_ir_frames(c) for c in source.camera_names):
            raise SessionError(f"{args.source}: --ir, but this session has no IR frames to replay "
                             "(make one with `station-sim make … --ir`)")
        fps = source.rig.fps if source.rig is not None else 30.0
        return ReplayRig(args.source, realtime=True, length=max(1, round(args.seconds * fps)),
                         faults=[parse_fault(f) for f in args.fault])
    if args.fault:
        raise SessionError("--fault is for --rig sim")
    from .kinect import rig_from_config
    return rig_from_config(args.config)


def _record(args) -> int:
    from .record import record
    rig = _rig(args)
    config = getattr(rig, "config", None)
    live = _live_check(args.check_calibration) if args.check_calibration else None
    preview = None
    if args.preview_port is not None:
        live, preview = _with_preview(args, live)
    res = record(rig, args.session, seconds=args.seconds, name=args.name, scene=args.scene,
                 capture_settings=config.capture_settings() if config is not None else None,
                 progress=not args.quiet, ir=args.ir or bool(getattr(config, "ir", False)), live_check=live)
    print(json.dumps({"session": str(res.session), "framesets": res.framesets, "complete": res.complete,
                      "dropped_by_host": res.dropped_by_host, "missing_per_camera": res.missing,
                      "seconds": round(res.seconds, 2), "spool_mb_per_s": round(res.spool_mb_per_s, 1),
                      "stop_reason": res.stop_reason,
                      **({"calibration_check": res.live_check.summary()}
                         if getattr(res.live_check, "summary", None) is not None else {}),
                      **({"preview": preview["live"].summary()} if preview and preview.get("live") else {})},
                     indent=1))
    return 0


def _preview_poses(args) -> dict:
    """world→camera per camera for the preview: the calibration named, or a sim source's own."""
    cal = args.check_calibration or args.preview_calibration
    if cal:
        from calibrate.calibration import read_calibration
        return read_calibration(cal).require_poses()
    if args.rig == "sim" and args.source:
        from .session import open_session
        s = open_session(args.source)
        return {c: s.cameras[c].world_to_camera for c in s.camera_names if s.cameras[c].world_to_camera is not None}
    return {}


def _with_preview(args, live):
    """The recorder's per-frameset hook extended with the live preview: a port in use stops the
    command before anything is recorded; the preview starts once the rig is open (it needs the
    units' lenses). Returns the hook and {"live": the preview, once made}."""
    from .preview import LivePreview, PreviewError, port_problem
    if not args.preview_rate > 0:
        raise PreviewError(f"--preview-rate {args.preview_rate}: must be > 0")
    why = port_problem(args.preview_host, args.preview_port)
    if why:
        raise PreviewError(f"--preview-port: {why}; pick another")
    poses = _preview_poses(args)
    state = {"live": None}

    def make(info):
        missing = [c.name for c in info.cameras if c.name not in poses]
        if missing:
            print(f"station-capture record: preview: no pose for {missing} (give --preview-calibration); "
                  "they are drawn in their own frame", file=sys.stderr, flush=True)
        checker = live(info) if live is not None else None
        state["live"] = LivePreview(info, args.preview_port, poses, host=args.preview_host,
                                    rate_hz=args.preview_rate)
        print(f"station-capture record: live preview at {state['live'].url}", file=sys.stderr, flush=True)
        return _Both(checker, state["live"])
    return make, state


class _Both:
    """The calibration check and the preview behind the recorder's one hook (each offer returns
    at once); ``summary`` is the calibration check's, as the recorder reports it."""

    def __init__(self, checker, preview):
        self.checker, self.preview = checker, preview
        if checker is not None:
            self.summary = checker.summary

    def offer(self, fs) -> bool:
        took = self.checker.offer(fs) if self.checker is not None else False
        return self.preview.offer(fs) or took

    def close(self) -> None:
        if self.checker is not None:
            self.checker.close()
        self.preview.close()


def _report(command: str, problems: list[str]) -> int:
    """Partial failures: one stderr line each, and exit status 2 when there are any."""
    for p in problems:
        print(f"station-capture {command}: {p}", file=sys.stderr)
    return 2 if problems else 0


def _live_check(calibration: str):
    """A factory of the live calibration check against ``calibration`` (its warnings go to
    stderr as they come)."""
    from calibrate.calibration import read_calibration
    from calibrate.live import LiveCheck
    poses = read_calibration(calibration).require_poses()

    def make(info):
        missing = [c.name for c in info.cameras if c.name not in poses]
        if missing:
            raise ValueError(f"{calibration}: no pose for {missing}")
        return LiveCheck(info, poses, on_warning=lambda w: print(f"station-capture record: {w.text}", file=sys.stderr,
                                                                 flush=True))
    return make


def _recover(args) -> int:
    from .record import recover
    res = recover(args.session)
    print(json.dumps({"session": str(res.session), "framesets": res.framesets, "camera_frames": res.camera_frames,
                      "removed_partial_files": res.removed_partial_files,
                      "journal_truncated": res.journal_truncated, "damaged_lines": res.damaged_lines,
                      "rejournaled": res.rejournaled, "unreadable": res.unreadable,
                      "problems": res.problems}, indent=1))
    return _report("recover", res.unreadable + res.problems)


def _finalize(args) -> int:
    from .finalize import finalize
    if args.calibration is not None and args.factory:
        raise SessionError("finalize: --calibration and --factory exclude each other")
    res = finalize(args.session, workers=args.workers, drop_spool=args.drop_spool,
                   png_compression=args.png_compression, progress=not args.quiet,
                   calibration=args.calibration, factory=args.factory)
    for note in res.notes:
        print(f"station-capture finalize: {note}", file=sys.stderr)
    for m in res.missing:
        print(f"station-capture finalize: {m.camera} frame {m.n} not written: {m.why}", file=sys.stderr)
    print(json.dumps({"session": str(res.session), "framesets": res.framesets, "written": res.written,
                      "skipped": res.skipped, "missing": [m.to_dict() for m in res.missing],
                      "finalized": res.finalized, "spool_dropped": res.spool_dropped,
                      "calibration": res.calibration or "factory", "calibration_digest": res.calibration_digest,
                      "sources": res.sources, "remade_cameras": res.remade_cameras,
                      "written_per_camera": res.written_per_camera, "notes": res.notes,
                      "seconds": round(res.elapsed_s, 2), "framesets_per_s": round(res.framesets_per_s, 2)},
                     indent=1))
    if not res.finalized:
        print(f"station-capture finalize: {len(res.missing)} camera-frame(s) not written; the session stays "
              "'recorded' (docs/reliability.md says what to do for each reason)", file=sys.stderr)
    return 0 if res.finalized else 2


def _import_mkv(args) -> int:
    from .mkv import import_mkv
    root = import_mkv(args.files, args.session, finalize=not args.no_finalize, progress=not args.quiet)
    print(json.dumps({"session": str(root), "state": json.loads((root / "session.json").read_text())["state"]}))
    return 0


def _lights(args) -> int:
    from .lights import run_lights
    return run_lights(args)


def _publish(args) -> int:
    from .publish import publish
    res = publish(args.session, calibration=args.calibration, views=args.views)
    for other in res.other_scenes:
        print(f"station-capture publish: {res.session / 'camera_pose'} also holds scene {other!r} (kept)",
              file=sys.stderr)
    print(json.dumps({"session": str(res.session), "scene": res.scene,
                      "calibration": None if res.calibration is None else str(res.calibration),
                      "views_from": None if res.views_from is None else str(res.views_from),
                      "files": [p.relative_to(res.session).as_posix() for p in res.files]}, indent=1))
    return 0


def _info(args) -> int:
    from .session import open_session
    s = open_session(args.session, camera_pose_dir=args.camera_pose, scene=args.scene)
    journal = s.journal() if s.manifest is not None else []
    from .reconcile import account, deep_problems
    problems = account(s).problems if s.manifest is not None else []
    if args.deep:
        problems += deep_problems(s)
    summary = {
        "session": str(s.root), "name": s.name, "station_session": s.manifest is not None,
        "state": (s.manifest or {}).get("state"), "cameras": {}, "framesets_journaled": len(journal),
        "framesets_incomplete": sum(1 for j in journal if j.get("status") != "complete"),
    }
    for cam in s.camera_names:
        c = s.cameras[cam]
        summary["cameras"][cam] = {"serial": c.serial, "frames": len(s.camera_frames(cam)),
                                   "ir_frames": len(s.spool_ir_frames(cam)),
                                   "calibration": str(c.source), "posed": c.world_to_camera is not None,
                                   "fx_px": round(float(c.optimal.K[0, 0]), 3)}
    summary["problems"] = problems
    json.dump(summary, sys.stdout, indent=1)
    print()
    return _report("info", problems)


def main(argv: list[str] | None = None) -> int:
    return run(_parser(), argv, {"info": _info, "record": _record, "recover": _recover, "finalize": _finalize,
                                  "import-mkv": _import_mkv, "lights": _lights, "publish": _publish})


if __name__ == "__main__":
    sys.exit(main())
