"""The benchmarks' inputs: what the mesh and metrics benches measure is the depth they say.

``open_scene`` removes a calibration's depth bias itself, and the simulator's true calibration
carries one, so a bench that also applied it got the bias removed twice (issue 13, item 7).
"""
from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.depth_bias import apply_depth_bias

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _bench(name: str):
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    return importlib.import_module(name)


@pytest.fixture
def biased(make_session, tmp_path):
    """A two-camera published-layout session and a calibration.json whose depth bias differs
    per camera (a scale and an offset large enough that removing it twice shows)."""
    made = make_session(tmp_path, station=False, n_cameras=2, frame_numbers=(1,))
    bias = {"cam0": {"scale": 1.003, "offset_mm": -8.3}, "cam1": {"scale": 0.997, "offset_mm": 2.6}}
    doc = {"cameras": [{"name": cam, "K": made.optimal[k].K.tolist(), "world_to_camera": made.world_to_camera[k].tolist()}
                       for k, cam in enumerate(made.camera_names)], "depth_bias": bias}
    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps(doc))
    files = {cam: cv2.imread(str(made.path / "rgbd" / cam / "trans_depth" / "1_depth.png"), cv2.IMREAD_UNCHANGED)
             for cam in made.camera_names}
    return made, cal, bias, files


def test_mesh_bench_removes_the_bias_once(biased):
    made, cal, bias, files = biased
    raw, unbiased, missing = _bench("accuracy_process_mesh").bench_views(made.path, cal, 1)
    assert not missing and [v.camera for v in raw] == [v.camera for v in unbiased] == made.camera_names
    for r, u in zip(raw, unbiased):
        b = bias[r.camera]
        once = apply_depth_bias(files[r.camera], b["scale"], b["offset_mm"])
        np.testing.assert_array_equal(r.depth_mm, files[r.camera])
        np.testing.assert_array_equal(u.depth_mm, once)
        # the regression this guards is visible: a second removal moves depth by millimetres
        twice = apply_depth_bias(once, b["scale"], b["offset_mm"])
        assert np.abs(twice.astype(int) - once.astype(int))[once > 0].mean() > 2


def test_metrics_bench_depth_is_raw_or_removed_once(biased):
    made, cal, bias, files = biased
    bench = _bench("accuracy_metrics")
    raw = bench.open_bench_scene(made.path, cal, "raw")
    removed = bench.open_bench_scene(made.path, cal, "removed")
    for cam in made.camera_names:
        b = bias[cam]
        np.testing.assert_array_equal(raw.view(cam, 1).depth_mm, files[cam])
        np.testing.assert_array_equal(removed.view(cam, 1).depth_mm, apply_depth_bias(files[cam], b["scale"], b["offset_mm"]))


def test_a_bias_removed_row_without_a_bias_is_refused(biased, tmp_path):
    made, cal, _, _ = biased
    doc = json.loads(cal.read_text())
    del doc["depth_bias"]["cam1"]
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="cam1"):
        _bench("accuracy_process_mesh").bench_views(made.path, partial, 1)
    with pytest.raises(ValueError, match="cam1"):
        _bench("accuracy_metrics").open_bench_scene(made.path, partial, "removed")


def test_finalize_bench_times_what_finalize_writes(make_session, tmp_path):
    """The stage split makes finalize's own PNGs byte for byte, and the tiled session the
    throughput is measured on finalizes to the source frames' PNGs in every copy; today's code and
    the baseline agree."""
    from capture.finalize import finalize
    from capture.session import depth_relpath, rgb_relpath
    made = make_session(tmp_path, n_cameras=2, frame_numbers=(1, 2), dataset=False)
    h, w = made.spool_depth["cam0", 1].shape
    y, x = np.mgrid[0:h, 0:w]
    for cam, n in made.spool_depth:          # random depth would not survive registration
        np.save(made.path / "spool" / cam / f"{n}_depth.npy", (1500 + 10 * x + 5 * y + 37 * n).astype(np.uint16))
    assert finalize(made.path, workers=1, progress=False).finalized
    registered = cv2.imread(str(made.path / depth_relpath("cam0", 1)), cv2.IMREAD_UNCHANGED)
    assert (registered > 0).mean() > 0.5           # the comparison below is of real depth
    bench = _bench("bench_finalize")
    out = tmp_path / "stages"
    out.mkdir()
    for cam in made.camera_names:
        r = bench.stage_times(made.path, cam, 1, 1, out, None)
        assert all(r["equal"].values()), r["equal"]          # today's code against the baseline
        assert (out / f"{cam}_current_rgb.png").read_bytes() == (made.path / rgb_relpath(cam, 1)).read_bytes()
        assert (out / f"{cam}_current_depth.png").read_bytes() == (made.path / depth_relpath(cam, 1)).read_bytes()
    tiled = tmp_path / "tiled"
    assert bench.tiled_session(made.path, tiled, 3) == (3 * 2, 3 * 2 * len(made.camera_names))
    r = finalize(tiled, workers=1, progress=False)
    assert r.finalized and r.written == 3 * 2 * len(made.camera_names)
    for cam in made.camera_names:
        for n in range(1, 7):                       # the journal three times over: 1 2 1 2 1 2
            src = (n - 1) % 2 + 1
            assert (tiled / rgb_relpath(cam, n)).read_bytes() == (made.path / rgb_relpath(cam, src)).read_bytes()
            assert (tiled / depth_relpath(cam, n)).read_bytes() == (made.path / depth_relpath(cam, src)).read_bytes()


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_registered_copy_is_finalize_with_the_calibration_and_leaves_the_source(make_session, tmp_path):
    """The benches judge a stage on depth registered with the true calibration: the copy they
    make is what ``finalize(…, calibration=…)`` makes of the session itself, and the session
    they were given is not touched."""
    import shutil
    from capture.finalize import finalize
    from capture.session import depth_relpath, rgb_relpath
    made = make_session(tmp_path, n_cameras=2, frame_numbers=(1, 2), dataset=False)
    h, w = made.spool_depth["cam0", 1].shape
    y, x = np.mgrid[0:h, 0:w]
    for cam, n in made.spool_depth:
        np.save(made.path / "spool" / cam / f"{n}_depth.npy", (1500 + 10 * x + 5 * y + 37 * n).astype(np.uint16))
    # a calibration that differs from what the session has: cx moved by 3 px, another pose
    doc = {"cameras": [{"name": cam, "serial": made.serials[k], "image_size": list(made.intrinsics[k].size),
                        "K": (made.intrinsics[k].K + np.array([[0, 0, 3.0], [0, 0, 0], [0, 0, 0]])).tolist(),
                        "dist": np.asarray(made.intrinsics[k].dist).ravel().tolist(),
                        "K_optimal": (made.optimal[k].K + np.array([[0, 0, 3.0], [0, 0, 0], [0, 0, 0]])).tolist(),
                        "world_to_camera": made.world_to_camera[k].tolist()}
                       for k, cam in enumerate(made.camera_names)]}
    before = _tree(made.path)
    reference = tmp_path / "reference"
    shutil.copytree(made.path, reference)
    (tmp_path / "cal.json").write_text(json.dumps(doc))
    assert finalize(reference, calibration=tmp_path / "cal.json", workers=1, progress=False).finalized

    copy, cal = _bench("_common").registered_copy(made.path, tmp_path / "work", doc, workers=1)
    assert _tree(made.path) == before
    assert json.loads(cal.read_text()) == doc
    plain = tmp_path / "plain"
    shutil.copytree(made.path, plain)
    assert finalize(plain, workers=1, progress=False).finalized
    for cam in made.camera_names:
        for n in (1, 2):
            for rel in (rgb_relpath(cam, n), depth_relpath(cam, n)):
                assert (copy / rel).read_bytes() == (reference / rel).read_bytes()
            # power: the calibration changed the images, so a copy that ignored it would fail above
            assert (copy / rgb_relpath(cam, n)).read_bytes() != (plain / rgb_relpath(cam, n)).read_bytes()
