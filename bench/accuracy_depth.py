"""Depth lens, depth→colour and depth bias against ground truth (figures for docs/accuracy.md).

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python bench/accuracy_depth.py length [SEEDS]
        take length (views per camera) against each error, IR + planes and planes alone, on
        the independent generator sim/depth_observations.py that the tests use (seeds the tests do not use)
    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python bench/accuracy_depth.py rig|rig-planes SESSION CAL_DIR
        station-calibrate rig on a sim session (rig-planes: its IR frames hidden)
    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python bench/accuracy_depth.py direct SESSION [truth|factory]
        the estimator on a sim session's spool without the rig solve (colour poses by solvePnP
        with the true or the reported colour lens), against ground truth
    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python bench/accuracy_depth.py ir-corners SESSION
        the IR board corners of a sim session against the true board poses, decoded and
        found where the factory calibration puts the board seen in colour
    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python bench/accuracy_depth.py session SESSION CAL_DIR
        a station-calibrate rig result on a sim session against its ground_truth/cameras.json:
        factory error and calibrated error per camera
"""
import json
import sys
import time
from pathlib import Path

import _common  # noqa: F401  (puts the repository on sys.path)
import numpy as np

from sim.truth import transform_error


def _d2c_err(T, T_true):
    e = transform_error(T, T_true)
    return e["deg"], e["mm"]


def length(seeds=(101, 102)):
    import sim.depth_observations as t
    from calibrate.depth_camera import estimate_depth_calibration
    fac = t.factory()
    a0, m0 = _d2c_err(fac.depth_to_color, t.TRUE_D2C)
    fx0 = 100 * (fac.depth.K[0, 0] / t.TRUE_DEPTH.K[0, 0] - 1)
    print(f"factory: depth→colour {a0:.3f}° / {m0:.2f} mm, depth fx {fx0:+.3f} %, bias scale 1, offset 0 "
          f"(truth {t.TRUE_BIAS[0]:.4f}, {t.TRUE_BIAS[1] * 1e3:.1f} mm)")
    print("| source | views | d2c ° (σ) | d2c mm (σ) | depth fx % | depth cx px | scale − true | offset − true mm "
          "| kept | s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for ir, views, joint in [(True, 6, True), (True, 12, True), (True, 18, True), (True, 24, True),
                             (True, 18, False), (False, 12, True), (False, 24, True)]:
        rows = []
        for seed in seeds:
            take = t.make_take(seed, views, ir=ir)
            if not joint:
                take.pop("color_corners")          # the rig's board poses taken as exact
            t0 = time.perf_counter()
            rec = estimate_depth_calibration("cam", fac, t.BOARD, **take)
            dt = time.perf_counter() - t0
            a, m = _d2c_err(rec.depth_to_color, t.TRUE_D2C)
            rows.append((a, rec.std.get("rotation_deg", 0), m, rec.std.get("translation_mm", 0),
                         100 * (rec.depth.K[0, 0] / t.TRUE_DEPTH.K[0, 0] - 1), rec.depth.K[0, 2] - t.TRUE_DEPTH.K[0, 2],
                         rec.scale - t.TRUE_BIAS[0], rec.offset_mm - t.TRUE_BIAS[1] * 1e3, dt,
                         ",".join(k for k in rec.kept_factory if k not in ("k4", "k5", "k6")) or "—"))
        worst = lambda i: max(abs(r[i]) for r in rows)
        print(f"| {'ir' if ir else 'planes'}{'' if joint else ', poses fixed'} | {views} | {worst(0):.3f} ({worst(1):.3f}) | {worst(2):.2f} ({worst(3):.2f}) "
              f"| {worst(4):.3f} | {worst(5):.2f} | {worst(6):.5f} | {worst(7):.2f} | {' / '.join(r[9] for r in rows)} "
              f"| {max(r[8] for r in rows):.1f} |")
    print(f"(worst of seeds {list(seeds)}; σ as reported; 'kept' lists parameters kept at factory per seed)")


def session(ses_dir, cal_dir):
    truth = {c["name"]: c for c in json.loads((Path(ses_dir) / "ground_truth" / "cameras.json").read_text())["cameras"]}
    cal = json.loads((Path(cal_dir) / "calibration.json").read_text())
    print("| camera | source | d2c factory ° / mm | d2c calibrated ° / mm (σ) | depth fx factory → calibrated % "
          "| depth cx factory → calibrated px | bias scale (true) | offset mm (true) |")
    print("|---|---|---|---|---|---|---|---|")
    for c in cal["cameras"]:
        tr = truth[c["name"]]
        if "depth_to_color" not in c:
            print(f"| {c['name']} | — | no depth calibration in {cal_dir} |")
            continue
        fa, fm = _d2c_err(c["factory"]["depth_to_color"], tr["depth_to_color"])
        ca, cm = _d2c_err(c["depth_to_color"], tr["depth_to_color"])
        Kt = np.asarray(tr["depth"]["K"])
        Kf, Kc = np.asarray(c["factory"]["depth"]["K"]), np.asarray(c["depth"]["K"])
        b = cal.get("depth_bias", {}).get(c["name"], {})
        dm = tr["depth_model"]
        s = c.get("depth_std", {})
        print(f"| {c['name']} | {c['depth_source']} | {fa:.3f} / {fm:.2f} | {ca:.3f} / {cm:.2f} "
              f"({s.get('rotation_deg') or 0:.3f} / {s.get('translation_mm') or 0:.2f}) "
              f"| {100 * (Kf[0, 0] / Kt[0, 0] - 1):+.3f} → {100 * (Kc[0, 0] / Kt[0, 0] - 1):+.3f} "
              f"| {Kf[0, 2] - Kt[0, 2]:+.2f} → {Kc[0, 2] - Kt[0, 2]:+.2f} "
              f"| {b.get('scale', float('nan')):.5f} ({dm['scale']:.5f}) "
              f"| {b.get('offset_mm', float('nan')):+.2f} ({dm['offset_mm']:+.2f}) |")


def rig(ses_dir, out_dir, board_spec="charuco:7x5:0.15:0.11:DICT_5X5_100", ir=True):
    """``station-calibrate rig SESSION`` (the sim's board); ``ir=False`` hides the spool's IR, for
    the planes-only figures."""
    from types import SimpleNamespace

    from calibrate.cli import rig_command
    from capture.session import Session
    if not ir:
        Session.read_spool_ir = lambda self, cam, n: None
    t0 = time.perf_counter()
    rig_command(SimpleNamespace(images=[str(ses_dir)], board=board_spec, intrinsics=None, out=str(out_dir)))
    print(f"rig + depth calibration: {time.perf_counter() - t0:.0f} s")


def direct(ses_dir, board_spec="charuco:7x5:0.15:0.11:DICT_5X5_100", colour="truth"):
    """The depth estimator on a sim session without the rig solve (which a short take cannot
    link): each view's colour board pose from solvePnP on the colour corners with the true
    (``colour="truth"``) or the reported (``"factory"``) colour lens; against ground truth."""
    import cv2

    from calibrate.depth_camera import detect_ir, estimate_depth_calibration, format_depth_calibration
    from calibrate.targets import detect, parse_board
    from calibrate.camera import FactoryCalibration, Intrinsics
    from capture.session import open_session
    board = parse_board(board_spec)
    ses = open_session(ses_dir)
    truth = {c["name"]: c for c in json.loads((Path(ses_dir) / "ground_truth" / "cameras.json").read_text())["cameras"]}
    print("| camera | views (IR) | d2c factory ° / mm | d2c calibrated ° / mm (σ) | depth fx factory → calibrated % "
          "| depth cx factory → calibrated px | scale (true) | offset mm (true) | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for info in ses.rig.cameras:
        cam, tr = info.name, truth[info.name]
        lens = Intrinsics.from_dict(tr["color"]) if colour == "truth" else info.factory.color
        poses, cols, irs, deps = {}, {}, {}, {}
        for n in ses.spool_frames(cam):
            color, depth = ses.read_spool(cam, n)
            img = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR) if isinstance(color, bytes) else color
            d = detect(board, img)
            if d is None or len(d.ids) < 12:
                continue
            ok, rvec, tvec = cv2.solvePnP(board.object_points(d.ids), d.corners, lens.K, lens.dist)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
            poses[n], cols[n], deps[n] = T, (d.ids, d.corners), depth
            ir = ses.read_spool_ir(cam, n)
            if ir is not None:
                found = detect_ir(board, ir)
                if found is not None:
                    irs[n] = found
        fac = FactoryCalibration(lens, info.factory.depth, info.factory.depth_to_color)
        t0 = time.perf_counter()
        rec = estimate_depth_calibration(cam, fac, board, poses, ir_corners=irs, color_corners=cols, depth=deps)
        dt = time.perf_counter() - t0
        fa, fm = _d2c_err(info.factory.depth_to_color, tr["depth_to_color"])
        ca, cm = _d2c_err(rec.depth_to_color, tr["depth_to_color"])
        Kt, Kf, Kc = np.asarray(tr["depth"]["K"]), info.factory.depth.K, rec.depth.K
        dm = tr["depth_model"]
        s = rec.std
        print(f"| {cam} | {len(poses)} ({rec.n_ir_views}) | {fa:.3f} / {fm:.2f} | {ca:.3f} / {cm:.2f} "
              f"({s.get('rotation_deg', 0):.3f} / {s.get('translation_mm', 0):.2f}) "
              f"| {100 * (Kf[0, 0] / Kt[0, 0] - 1):+.3f} → {100 * (Kc[0, 0] / Kt[0, 0] - 1):+.3f} "
              f"| {Kf[0, 2] - Kt[0, 2]:+.2f} → {Kc[0, 2] - Kt[0, 2]:+.2f} | {rec.scale:.5f} ({dm['scale']:.5f}) "
              f"| {rec.offset_mm:+.2f} ({dm['offset_mm']:+.2f}) | {dt:.1f} |", flush=True)
        print(format_depth_calibration(rec), file=sys.stderr)


def ir_corners(ses_dir, board_spec="charuco:7x5:0.15:0.11:DICT_5X5_100"):
    """IR board corners of a sim session against the true board poses and depth lens: those the
    markers give (``detect_ir``) and those found where the factory calibration puts the board
    seen in colour (``guess=``, the colour pose from the colour corners and the reported lens,
    as the calibration assistant does), by board distance."""
    import cv2

    from calibrate.camera import project
    from calibrate.depth_camera import color_pose, detect_ir, ir_guess
    from calibrate.targets import detect, parse_board
    from capture.session import open_session
    board = parse_board(board_spec)
    ses = open_session(ses_dir)
    gt = Path(ses_dir) / "ground_truth"
    truth = {c["name"]: c for c in json.loads((gt / "cameras.json").read_text())["cameras"]}
    poses = json.loads((gt / "board.json").read_text())["world_from_board"]
    errs = {}
    views = {}
    for info in ses.rig.cameras:
        cam, t = info.name, truth[info.name]
        W2D, K, dist = (np.asarray(t["world_to_depth"]), np.asarray(t["depth"]["K"]), np.asarray(t["depth"]["dist"]))
        for n in ses.spool_frames(cam):
            ir = ses.read_spool_ir(cam, n)
            color, _ = ses.read_spool(cam, n)
            d = detect(board, cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR))
            T_cb = color_pose(board, info.factory.color, d.ids, d.corners) if d is not None else None
            if ir is None or T_cb is None:
                continue
            plain = detect_ir(board, ir)
            found = detect_ir(board, ir, guess=ir_guess(info.factory, T_cb))
            T = W2D @ np.asarray(poses[str(n)])
            band = "near (< 2 m)" if T[2, 3] < 2.0 else "far (≥ 2 m)"
            views.setdefault(band, [0, 0, 0])
            views[band][0] += 1
            views[band][1] += plain is not None and len(plain[0]) >= 6
            views[band][2] += found is not None and len(found[0]) >= 6
            if found is None:
                continue
            ids, uv = found
            decoded = np.isin(ids, plain[0]) if plain is not None else np.zeros(len(ids), bool)
            X = board.object_points(ids)
            e = np.linalg.norm(project(X @ T[:3, :3].T + T[:3, 3], K, dist) - uv, axis=1)
            errs.setdefault((band, "decoded"), []).extend(e[decoded])
            errs.setdefault((band, "guided"), []).extend(e[~decoded])
    print("| board | views seen in colour | with ≥ 6 IR corners: decoded / with the guess | corners | how found | median px | p95 px | max px |")
    print("|---|---|---|---|---|---|---|---|")
    for (band, how), e in sorted(errs.items()):
        e = np.asarray(e)
        if e.size:
            v = views[band]
            print(f"| {band} | {v[0]} | {v[1]} / {v[2]} | {e.size} | {how} | {np.median(e):.3f} | "
                  f"{np.percentile(e, 95):.2f} | {e.max():.2f} |")


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "length"
    if what == "length":
        length(tuple(int(s) for s in sys.argv[2].split(",")) if len(sys.argv) > 2 else (101, 102))
    elif what == "session":
        session(sys.argv[2], sys.argv[3])
    elif what == "ir-corners":
        ir_corners(sys.argv[2])
    elif what == "direct":
        direct(sys.argv[2], colour=sys.argv[3] if len(sys.argv) > 3 else "truth")
    elif what in ("rig", "rig-planes"):
        rig(sys.argv[2], sys.argv[3], ir=what == "rig")
    else:
        raise SystemExit(f"unknown mode {what!r}: length | session")
