"""``make demo``: the station's main job on the built-in synthetic scene.

Stages run in order and each prints what it made. A stage whose output is already complete
(same parameters) is reused, so a second run is fast.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

DEMO_FRAMES = 6
DEMO_SEED = 0
DEMO_CALIB_FRAMES = 96
DEMO_KNOCK = "cam1:0.2deg:5mm@7"     # the issue's smallest knock, in a 12-frameset take
DEMO_KNOCK_FRAMES = 12
DEMO_SPLAT_SCALE = 1 / 12             # 160 × 90: what a CPU trains in about a minute
DEMO_SPLAT_ITERATIONS = 100


def _complete(session: Path, sequence: str, frames: int, seed: int) -> bool:
    try:
        m = json.loads((session / "session.json").read_text())
    except (OSError, ValueError):
        return False
    sim = m.get("capture", {}).get("sim", {})
    return (m.get("state") == "finalized" and m.get("frames", {}).get("count") == frames
            and sim.get("sequence") == sequence and sim.get("seed") == seed
            and sim.get("factory_error") == "typical")


def synthesize(out: Path, sequence: str, frames: int, seed: int) -> Path:
    from .make import make_session
    session = out / f"lab_{sequence}"
    if _complete(session, sequence, frames, seed):
        print(f"[sim] {session} is complete, reusing it")
        return session
    if session.exists():
        shutil.rmtree(session)
    res = make_session(session, sequence=sequence, frames=frames, seed=seed)
    print(f"[sim] {sequence}: {res.n_frames} framesets × 4 cameras in {res.seconds:.0f} s → {session}")
    return session


def replay(session: Path) -> dict:
    from .replay import replay_report
    report = replay_report(session)
    cams = report["cameras"]
    print(f"[replay] {report['framesets']} framesets through the rig interface, {report['complete']} complete, "
          f"{report['framesets_per_s']} framesets/s; colour spread ≤ {report['max_color_spread_usec']} µs; "
          f"depth delays {report['depth_delays_usec']} µs; "
          f"{sum(c['delivered'] for c in cams.values())} camera frames, "
          f"{len(report['sync_problems'])} sync problems")
    return report


def record_and_finalize(world: Path, out: Path, frames: int) -> Path:
    """Record the synthetic world through the sim rig at line rate, then finalize it, as an
    operator would with real cameras."""
    import numpy as np

    from capture.finalize import finalize
    from capture.record import record
    from capture.session import open_session
    from .replay import ReplayRig

    session = out / "lab_recorded"
    done = (session / "session.json").exists() and json.loads((session / "session.json").read_text()).get("state") == "finalized"
    if done:
        print(f"[capture] {session} is finalized, reusing it")
    else:
        if session.exists():
            shutil.rmtree(session)
        rec = record(ReplayRig(world, realtime=True, length=frames), session, seconds=frames / 30.0,
                     name="lab_recorded", scene="lab", progress=False)
        print(f"[capture] recorded {rec.framesets} framesets through the sim rig at 30 fps "
              f"({rec.complete} complete, {rec.dropped_by_host} dropped by the host, "
              f"{rec.spool_mb_per_s:.0f} MB/s to the spool)")
        fin = finalize(session, progress=True)
        print(f"[capture] finalized {fin.written} camera-frames in {fin.elapsed_s:.1f} s "
              f"({fin.framesets_per_s:.2f} framesets/s, {fin.workers} workers); "
              f"{len(fin.missing)} missing")
    # The simulator wrote its own dataset layout with the same factory calibration: the
    # recorded-then-finalized images must be the same pixels.
    a, b = open_session(session), open_session(world)
    if b.manifest.get("calibration"):
        print("[capture] (the simulator's capture is registered with the calibration now; the factory-finalized "
              "images were compared on the first run)")
        return session
    same = all(np.array_equal(a.read_rgb(c, n), b.read_rgb(c, n)) and
               np.array_equal(a.read_depth(c, n), b.read_depth(c, n))
               for c in a.camera_names for n in a.frame_numbers)
    print(f"[capture] finalized images {'equal' if same else 'DIFFER FROM'} the simulator's own, pixel for pixel")
    return session


def calibrate_rig(out: Path, frames: int, seed: int) -> Path:
    """Calibrate the rig from a ChArUco take (colour and IR) and show what the calibration fixed:
    per camera, the units' factory error beside what is left after calibrating."""
    from calibrate.cli import main as calibrate_main
    from .truth import calibration_errors, lens_errors

    sequence = synthesize(out, "charuco", frames, seed)
    calib_dir = out / "calibration"
    done = calib_dir / "calibration.json"
    if not (done.exists() and done.stat().st_mtime > (sequence / "session.json").stat().st_mtime):
        if calibrate_main(["rig", "--images", str(sequence), "--out", str(calib_dir)]) != 0:   # the board is the session's
            raise SystemExit("rig calibration failed")
    lens = lens_errors(sequence, done)
    pose = calibration_errors(done, sequence)
    print(f"[calibrate] against ground truth, factory → calibrated ({frames} framesets; poses relative to cam0):")
    print(f"  {'camera':6} {'colour fx %':>17} {'colour cx px':>15} {'depth fx %':>17} {'depth cx px':>15} "
          f"{'depth→colour ° / mm':>28} {'pose ° / mm':>13}")
    for cam, e in lens.items():
        f, c = e["factory"], e.get("calibrated", {})

        def pair(what, key, fmt):
            a = f[what][key]
            b = c.get(what, {}).get(key)
            return f"{a:{fmt}} → " + (f"{b:{fmt}}" if b is not None else "—".rjust(len(f'{a:{fmt}}')))
        d2c_f, d2c_c = f["depth_to_color"], c.get("depth_to_color")
        d2c = f"{d2c_f['deg']:.3f}/{d2c_f['mm']:.2f} → " + (f"{d2c_c['deg']:.3f}/{d2c_c['mm']:.2f}" if d2c_c else "—")
        print(f"  {cam:6} {pair('color', 'fx_pct', '+.3f'):>17} {pair('color', 'cx_px', '+.2f'):>15} "
              f"{pair('depth', 'fx_pct', '+.3f'):>17} {pair('depth', 'cx_px', '+.2f'):>15} {d2c:>28} "
              f"{pose[cam]['rotation_deg']:.3f}/{pose[cam]['translation_mm']:.2f}")
    return calib_dir


def reregister(capture: Path, calibration: Path) -> None:
    """Finalize the capture again with the calibrated depth lenses and depth→colour, and show
    how far each registration puts depth from the true surface."""
    from calibrate.calibration import read_calibration
    from capture.finalize import finalize
    from .truth import lens_of, registration_surface_error_mm

    cal_path = calibration / "calibration.json"
    fin = finalize(capture, calibration=cal_path, progress=False)
    print(f"[register] {capture} finalized again with {cal_path}: {fin.written} camera-frames re-made")
    truth = {c["name"]: c for c in json.loads((capture / "ground_truth" / "cameras.json").read_text())["cameras"]}
    cal = read_calibration(cal_path)
    print("[register] registered depth against the true surface (median mm; the frame's noise-free depth "
          "through each registration — a perfect one gives 0):")
    for cam, t in truth.items():
        c = cal.camera(cam)
        # each registration with the colour lens it registers into (calibration.json's is the
        # camera entry itself)
        regs = [("factory", lens_of(t["factory"]["depth"]), t["factory"]["depth_to_color"], lens_of(t["factory"]["color"]))]
        if c.depth is not None:
            regs.append(("calibrated", c.depth, c.depth_to_color, c.color))
        regs.append(("perfect", lens_of(t["depth"]), t["depth_to_color"], lens_of(t["color"])))
        err = {what: registration_surface_error_mm(capture, cam, depth, d2c, color=col) for what, depth, d2c, col in regs}
        print(f"  {cam}: " + ", ".join(f"{k} {v:.2f} mm" for k, v in err.items()))


def align_rig(out: Path, capture: Path, calibration: Path) -> Path:
    """Align the calibrated rig to the room's photogrammetry mesh with the wall tags, and compare
    the cameras' poses in the mesh frame with the truth."""
    from align.cli import main as align_main
    from .truth import alignment_errors

    align_dir = out / "align"
    mesh = capture / "photogrammetry" / "lab" / "lab.obj"
    done = align_dir / "align.json"
    # made after the calibration, and with this command's tag corners
    if not (done.exists() and done.stat().st_mtime > (calibration / "calibration.json").stat().st_mtime
            and json.loads(done.read_text()).get("config", {}).get("corners") == "rays"):
        if align_main(["apriltag", str(capture), "--mesh", str(mesh), "--calibration", str(calibration / "calibration.json"),
                       "--tag-size", "0.3", "--corners", "rays", "--out", str(align_dir)]) != 0:
            raise SystemExit("alignment failed")
    e = alignment_errors(align_dir / "align.json", capture, calibration / "calibration.json")
    print(f"[align] cameras in the mesh frame against ground truth (calibration and alignment together): "
          f"rotation ≤ {e['rotation_deg']:.3f}°, camera centre ≤ {e['translation_mm']:.1f} mm, "
          f"scale {e['scale_pct']:+.3f} %")
    return align_dir


def process_capture(out: Path, capture: Path, aligned: Path, frames: str) -> Path:
    """Every representation of the captured frames in the aligned world, and the point cloud
    and mesh of the first frame against the scene's true geometry."""
    from geometry.ply import read_ply
    from process.cli import main as process_main
    from process.metrics import compare, load_mesh, mesh_from_arrays
    from process.run import output_paths
    from process.scene import open_scene
    from .truth import truth_mesh

    processed = out / "processed"
    if process_main(["run", str(capture), "--calibration", str(aligned / "calibration.json"), "--frames", frames,
                     "--preset", "fast", "--out", str(processed)]) != 0:
        raise SystemExit("processing failed")
    scene = open_scene(capture, calibration=aligned / "calibration.json")
    n = int(frames.split("-")[0].split(",")[0])
    paths = output_paths(processed, scene, n)
    truth = mesh_from_arrays(*truth_mesh(capture, n, frame="mesh"))
    ply = read_ply(paths["ptcl"])
    for what, geometry in (("point cloud", np.c_[ply["x"], ply["y"], ply["z"]]), ("mesh", load_mesh(paths["mesh"]))):
        e = compare(geometry, truth).in_mm()
        print(f"[process] frame {n} {what} against the true geometry: accuracy {e['accuracy_mm']:.1f} mm (mean "
              f"distance to the true surface); {e['completion_ratio']:.0%} of the room's surface within 5 cm "
              f"(the depth cameras' range reaches about 40 % of it)")
    return processed


def describe(out: Path, capture: Path, aligned: Path, processed: Path, frames: str) -> Path:
    """The dataset description of the captured session: its Table-4 row and the Fig. 6 plots."""
    from process.cli import main as process_main
    desc = out / "description"
    print("[describe] the session's Table-4 row (GCS_SSIM≥0.98 by bisection over the decimation ladder):")
    if process_main(["metrics", "describe", str(capture), "--calibration", str(aligned / "calibration.json"),
                     "--frames", frames, "--geometry", str(processed), "--out", str(desc)]) != 0:
        raise SystemExit("dataset description failed")
    return desc


def compress(out: Path, capture: Path, aligned: Path) -> Path:
    """The compression benchmark (Section 5) on every captured frame, on fewer points than the
    full sweep (QP 5/25/45, Draco 0/8/14 bits, distortion on one frame) to keep the demo short."""
    from process.cli import main as process_main
    comp = out / "compress"
    done = comp / "compress.json"
    inputs = (capture / "session.json", aligned / "calibration.json")
    if done.exists() and all(done.stat().st_mtime > p.stat().st_mtime for p in inputs):
        print(f"[compress] reused {done} (newer than the capture and the alignment)")
        return comp
    print("[compress] bitrate against multi-view SSIM, Chamfer and RMSE of each pipeline point:")
    if process_main(["compress", str(capture), "--calibration", str(aligned / "calibration.json"), "--qps", "5,25,45",
                     "--draco-bits", "0,8,14", "--eval-frames", "1", "--out", str(comp)]) != 0:
        raise SystemExit("compression benchmark failed")
    return comp


def train_splats(out: Path, seed: int) -> Path:
    """Trained splats (``station-process run --outputs splat``) of a two-frame lab at 160 × 90,
    on a CPU's budget, judged at the pose variants against the simulator's noise-free truth
    there; frame 2 warm-starts from frame 1. The truth lines up with the session finalized
    with its true calibration (the simulator's room frame)."""
    from capture.finalize import finalize
    from process.cli import main as process_main
    from .make import make_session
    from .novel import write_eval_views
    from .truth import truth_calibration
    session = out / "lab_small"
    if not _complete(session, "capture", 2, seed):
        if session.exists():
            shutil.rmtree(session)
        make_session(session, frames=2, seed=seed, scale=DEMO_SPLAT_SCALE)
    cal = out / "lab_small_truth_calibration.json"
    cal.write_text(json.dumps(truth_calibration(session)))
    finalize(session, calibration=cal)           # re-makes only what another calibration made
    views = write_eval_views(session, out / "splat_eval_views", [1, 2])
    trained = out / "splats"
    print(f"[splat] training {DEMO_SPLAT_ITERATIONS} iterations per frame at 160 × 90 on {session} "
          "(the presets' schedules are a GPU's; README, \"Trained splats\"):")
    if process_main(["run", str(session), "--outputs", "splat", "--out", str(trained), "--voxel", "0.1",
                     "--splat-iterations", str(DEMO_SPLAT_ITERATIONS), "--eval-views", str(views.parent)]) != 0:
        raise SystemExit("splat training failed")
    for ev in sorted(trained.glob("geometry/*/*/3dgs/model_*/splat_eval.json")):
        rec = json.loads(ev.read_text())
        print(f"[splat] frame {rec['frame']}, PSNR of the trained splats / their initialisation: " + "; ".join(
            f"{kind} {s['trained_psnr_db']:.1f} / {s['init_psnr_db']:.1f} dB" for kind, s in rec["summary"].items()))
    return trained


def check_knocked(out: Path, calibration: Path, seed: int) -> Path:
    """A later take of the same rig during which a tripod is knocked, checked from its footage
    with the rig's calibration as an operator would (``station-calibrate check --repair``), and
    the knock found against the one the simulator made."""
    from calibrate.calibration import read_calibration
    from calibrate.camera import invert_pose, rotation_angle_deg
    from calibrate.cli import main as calibrate_main
    from .bump import parse_bump
    from .make import make_session
    session = out / "lab_knocked"
    if _complete(session, "capture", DEMO_KNOCK_FRAMES, seed):
        print(f"[check] {session} is complete, reusing it")
    else:
        if session.exists():
            shutil.rmtree(session)
        make_session(session, frames=DEMO_KNOCK_FRAMES, seed=seed, bumps=(parse_bump(DEMO_KNOCK),))
    repaired = out / "check" / "calibration.json"
    print(f"[check] {session}: {DEMO_KNOCK_FRAMES} framesets, a tripod knocked during the take; "
          f"station-calibrate check --window 3 --repair {repaired}:")
    if calibrate_main(["check", str(session), "--calibration", str(calibration / "calibration.json"), "--window", "3",
                       "--repair", str(repaired)]) != 0:
        raise SystemExit("calibration check failed")
    before = read_calibration(calibration / "calibration.json").poses()
    truth = json.loads((session / "ground_truth" / "bumps.json").read_text())["bumps"]
    found = {m["camera"]: m for m in read_calibration(repaired).metadata.get("valid_from", [])}
    for t in truth:
        m = found.get(t["camera"])
        if m is None:
            print(f"[check] the knock of {t['camera']} at frameset {t['frameset']} was NOT found")
            continue
        est = np.asarray(m["world_to_camera"]) @ invert_pose(before[t["camera"]])
        true = np.asarray(t["delta_world_to_camera"])
        off_deg = rotation_angle_deg(est[:3, :3] @ true[:3, :3].T)
        off_mm = float(np.linalg.norm(invert_pose(est)[:3, 3] - invert_pose(true)[:3, 3]) * 1e3)
        print(f"[check] against the truth: {t['camera']} knocked by {t['spec']}, found at frameset {m['frameset']}; "
              f"the repaired pose's change is {off_deg:.3f}° / {off_mm:.2f} mm from the knock (target 0.05° / 2 mm)")
    return repaired


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.demo", description=__doc__)
    p.add_argument("--out", default="demo_out", help="where the demo writes (default demo_out/)")
    p.add_argument("--frames", type=int, default=DEMO_FRAMES)
    p.add_argument("--seed", type=int, default=DEMO_SEED)
    p.add_argument("--calib-frames", type=int, default=DEMO_CALIB_FRAMES,
                   help="framesets of the ChArUco calibration sequence")
    p.add_argument("--process-frames", default="1-2", help="frames of the capture to process (default 1-2)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    capture = synthesize(out, "capture", args.frames, args.seed)
    report = replay(capture)
    recorded = record_and_finalize(capture, out, args.frames)
    calibration = calibrate_rig(out, args.calib_frames, args.seed)
    reregister(capture, calibration)
    aligned = align_rig(out, capture, calibration)
    processed = process_capture(out, capture, aligned, args.process_frames)
    description = describe(out, capture, aligned, processed, args.process_frames)
    compressed = compress(out, capture, aligned)
    splats = train_splats(out, args.seed)
    repaired = check_knocked(out, calibration, args.seed)
    print(f"\nDemo done in {time.perf_counter() - t0:.0f} s. Made:")
    print(f"  {capture}/rgbd/cam*/rgb, trans_depth   the dataset layout (1920×1080, registered depth)")
    print(f"  {capture}/spool, frames.jsonl          the raw record: MJPEG colour + depth as the Kinects deliver it")
    print(f"  {capture}/ground_truth                 true lenses, poses, depth, meshes, tags")
    print(f"  {capture}/photogrammetry/lab/lab.obj    the room's textured mesh in its own frame")
    print(f"  {recorded}                     the same scene recorded through the sim rig and finalized")
    print(f"  {calibration}/calibration.json      the rig calibrated from the ChArUco sequence, with plots")
    print(f"  {aligned}/calibration.json            the rig in the photogrammetry mesh's frame; overlays, residuals")
    print(f"  {processed}/geometry                      point clouds, textured meshes, splats (+ COLMAP, transforms.json)")
    print(f"  {processed}/camera_pose/cam_views          the pose variants: original, shifted, interpolated, random")
    print(f"  {description}/table4.md, *.png            the dataset description: Table-4 row, SI–TI and depth-SI–V-TI plots")
    print(f"  {compressed}/compress.json, fig9_compression.png   the compression benchmark: rate against distortion")
    print(f"  {splats}/geometry/*/*/3dgs   trained splats of a 160 × 90 lab, 3DGS layout, with splat_eval.json")
    print(f"  {repaired}          a knocked take's calibration, repaired from its footage")
    print(f"\nTo look at it in the browser: station-view {processed} {aligned}   (README, \"3D viewer\")")
    return 0 if report["complete"] == report["framesets"] else 1


if __name__ == "__main__":
    sys.exit(main())
