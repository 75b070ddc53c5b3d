"""Alignment of the rig to the photogrammetry mesh: the geometry (analytic cases), the mesh
reader and renderer, tags found on the mesh, and the whole command on the synthetic scene
against its known similarity."""
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from align.cli import main as align_main
from geometry.obj import read_obj, scale_obj
from geometry.raycast import MeshRenderer
from align.mesh_tags import find_tags_in_mesh, read_tags_file
from align.rig_tags import TagObservation, corners_from_depth, fuse_tags, plane_from_depth, triangulate
from align.similarity import AlignError, Similarity, collinearity, ransac_tags, umeyama
from calibrate.camera import look_at, transform_points
from sim.truth import alignment_errors, truth_calibration

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"


def _random_similarity(seed: int, scale: float | None = None) -> Similarity:
    rng = np.random.default_rng(seed)
    return Similarity(float(rng.uniform(0.3, 3.0)) if scale is None else scale,
                      Rotation.random(random_state=seed).as_matrix(), rng.uniform(-10, 10, 3))


# ---- geometry ---------------------------------------------------------------------------------

def test_umeyama_recovers_a_similarity_exactly():
    sim = _random_similarity(1)
    src = np.random.default_rng(2).normal(size=(20, 3))
    est = umeyama(src, sim.apply(src))
    assert est.scale == pytest.approx(sim.scale, rel=1e-12)
    np.testing.assert_allclose(est.R, sim.R, atol=1e-12)
    np.testing.assert_allclose(est.t, sim.t, atol=1e-10)
    rigid = umeyama(src, Similarity(1.0, sim.R, sim.t).apply(src), with_scale=False)
    assert rigid.scale == 1.0 and np.allclose(rigid.R, sim.R, atol=1e-12)


def test_umeyama_never_returns_a_reflection():
    src = np.random.default_rng(3).normal(size=(10, 3))
    est = umeyama(src, src * [1, 1, -1])           # the best orthogonal map is a mirror
    assert np.linalg.det(est.R) == pytest.approx(1.0)


def _tags(sim: Similarity, centres_m: np.ndarray, size_m: float = 0.3):
    """Tags (4 corners each) in a world frame, and their images under ``sim``."""
    sq = np.array([[1, -1, 0], [-1, -1, 0], [-1, 1, 0], [1, 1, 0]]) * size_m / 2
    src = {i: c + sq @ Rotation.random(random_state=i).as_matrix().T for i, c in enumerate(centres_m)}
    return src, {i: sim.apply(p) for i, p in src.items()}


ROOM_TAGS_M = np.array([[3.3, -2, 1.5], [3.3, 2, 1.6], [-3.3, 1, 1.4], [-3.3, -2.5, 1.7], [0, 4.2, 1.5], [1, -4.2, 1.2]])


def test_ransac_ignores_a_tag_that_moved():
    sim = _random_similarity(4)
    src, dst = _tags(sim, ROOM_TAGS_M)
    src[2] = src[2] + [0.0, 0.4, 0.0]                 # a tag taken off the wall and put back elsewhere
    rng = np.random.default_rng(5)
    noisy = {i: p + rng.normal(0, 0.002, p.shape) for i, p in src.items()}
    est, inliers, res = ransac_tags(noisy, dst)
    assert inliers == [0, 1, 3, 4, 5]
    assert res[2] == pytest.approx(0.4, abs=0.05)
    assert abs(est.scale / sim.scale - 1) < 2e-3
    assert np.degrees(Rotation.from_matrix(est.R @ sim.R.T).magnitude()) < 0.1


def test_too_few_and_collinear_tags_are_refused():
    sim = _random_similarity(6)
    src, dst = _tags(sim, ROOM_TAGS_M[:2])
    with pytest.raises(AlignError, match="2 tag"):
        ransac_tags(src, dst)
    line = np.array([[0, 0, 1.5], [1, 0, 1.5], [2.5, 0, 1.5], [4, 0.001, 1.5]])
    assert collinearity(line) < 1e-3
    src, dst = _tags(sim, line)
    with pytest.raises(AlignError, match="one line"):
        ransac_tags(src, dst)


def test_plane_from_depth_gives_exact_corners_on_a_tilted_plane():
    K = np.array([[600.0, 0, 319.5], [0, 600, 239.5], [0, 0, 1]])
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    d = n @ np.array([0, 0, 2.0])                     # through (0, 0, 2 m), facing the camera
    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    z = d / (rays @ n)
    depth_mm = np.round(z * 1000).astype(np.uint16)
    depth_mm[240:250, 300:310] = 4000                 # a fly in front would be a few mm; a wrong patch is metres
    quad = np.array([[380.0, 180], [260, 180], [260, 300], [380, 300]])
    plane = plane_from_depth(depth_mm, quad, K)
    assert plane is not None
    assert abs(plane[0] @ n) == pytest.approx(1, abs=1e-5)
    X = corners_from_depth(quad, plane[:2], K)
    corner_rays = np.c_[(quad - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(4)]
    truth = corner_rays * (d / (corner_rays @ n))[:, None]
    assert np.abs(X - truth).max() < 0.5e-3           # rounding of the depth to whole mm
    assert plane[2] < 0.5                             # RMS mm over the inliers: the patch is out


def _ring_of_cameras():
    """Four 1080p cameras 3 m around a point 7 m away, as the room's wall tags are seen."""
    K = np.array([[920.0, 0, 959.5], [0, 920, 539.5], [0, 0, 1]])
    poses = {f"cam{k}": look_at([3 * np.cos(a), 3 * np.sin(a), 1.5], [7.0, 0.5, 1.2])
             for k, a in enumerate(np.linspace(0, np.pi / 2, 4))}
    return {c: K for c in poses}, poses


def _pixels(K, T, X):
    h = transform_points(T, X) @ K.T
    return h[:, :2] / h[:, 2:]


def test_triangulation_is_exact_and_beats_one_cameras_range():
    Ks, poses = _ring_of_cameras()
    X = np.array([7.0, 0.5, 1.2]) + np.random.default_rng(3).uniform(-0.15, 0.15, (4, 3))
    est, rms = triangulate({c: _pixels(Ks[c], poses[c], X) for c in poses}, poses, Ks)
    np.testing.assert_allclose(est, X, atol=1e-9)
    assert max(rms.values()) < 1e-6
    # 0.1 px of corner noise: the rig's metres of baseline against one camera's range, which a
    # tag's apparent size gives to ±(noise / size) of the distance.
    rng = np.random.default_rng(4)
    err = [np.linalg.norm(triangulate({c: _pixels(Ks[c], poses[c], X) + rng.normal(0, 0.1, (4, 2)) for c in poses},
                                      poses, Ks)[0] - X, axis=1).max() for _ in range(50)]
    size_px = np.linalg.norm(np.diff(_pixels(Ks["cam0"], poses["cam0"], X[:2]), axis=0))
    one_camera_range_mm = 7.0 * 0.1 / size_px * 1e3
    assert np.median(err) * 1e3 < one_camera_range_mm / 3, (np.median(err) * 1e3, one_camera_range_mm)


def test_rays_drop_a_camera_that_disagrees_and_fall_back_for_a_lone_camera():
    Ks, poses = _ring_of_cameras()
    X = np.array([7.0, 0.5, 1.2]) + np.array([[-0.15, 0, 0.15], [0.15, 0, 0.15], [0.15, 0, -0.15], [-0.15, 0, -0.15]])
    obs = []
    for c in poses:
        px = _pixels(Ks[c], poses[c], X) + (8.0 if c == "cam2" else 0.0)      # cam2 was knocked: 8 px off
        obs += [TagObservation(c, f, 1, px) for f in (1, 2)]
    lone = transform_points(poses["cam3"], X + 0.01)
    obs.append(TagObservation("cam3", 1, 2, _pixels(Ks["cam3"], poses["cam3"], X), pnp=lone))
    tags = fuse_tags(obs, poses, method="rays", intrinsics=Ks)
    assert tags[1].dropped_cameras == ["cam2"] and sorted(tags[1].reprojection_px) == ["cam0", "cam1", "cam3"]
    np.testing.assert_allclose(tags[1].corners, X, atol=1e-9)
    assert tags[1].n_observations == 8
    assert tags[2].reprojection_px == {} and tags[2].cameras == ["cam3"]
    np.testing.assert_allclose(tags[2].corners, X + 0.01, atol=1e-9)
    with pytest.raises(ValueError, match="intrinsics"):
        fuse_tags(obs, poses, method="rays")


# ---- mesh reader and renderer -----------------------------------------------------------------

@pytest.mark.skipif(not (SHARED / "textured_mesh").exists(), reason="../shared is absent")
def test_read_the_shared_textured_obj():
    m = read_obj(SHARED / "textured_mesh" / "crate.obj")
    assert m.triangles.shape == (12, 3)                # six quads, fanned
    assert len(m.textures) == 1 and m.textures[0].image.shape == (320, 320, 3)
    assert np.all(np.isfinite(m.uvs)) and np.all(m.material == 0)


def test_obj_errors_name_the_file_and_line(tmp_path):
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 x 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match=r"bad.obj:3: malformed 'v'"):
        read_obj(bad)
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n")
    with pytest.raises(ValueError, match="vertex that does not exist"):
        read_obj(bad)
    with pytest.raises(ValueError, match="cannot read"):
        read_obj(tmp_path / "none.obj")


def _quad_obj(path: Path, texture: np.ndarray, z_m: float = 2.0, half_m: float = 1.0) -> Path:
    import cv2
    cv2.imwrite(str(path.with_suffix(".png")), texture)
    path.with_suffix(".mtl").write_text(f"newmtl q\nmap_Kd {path.stem}.png\n")
    h = half_m
    path.write_text(f"mtllib {path.stem}.mtl\nv {-h} {-h} {z_m}\nv {h} {-h} {z_m}\nv {h} {h} {z_m}\nv {-h} {h} {z_m}\n"
                    "vt 0 1\nvt 1 1\nvt 1 0\nvt 0 0\nusemtl q\nf 1/1 2/2 3/3 4/4\n")
    return path


def test_render_of_a_textured_quad(tmp_path):
    tex = np.zeros((64, 64, 3), np.uint8)
    tex[:32, :32] = (255, 0, 0)                       # top-left quarter blue (BGR)
    tex[32:, 32:] = (0, 0, 255)                       # bottom-right quarter red
    r = MeshRenderer(read_obj(_quad_obj(tmp_path / "q.obj", tex)))
    K = np.array([[100.0, 0, 49.5], [0, 100, 49.5], [0, 0, 1]])
    out = r.render(K, np.eye(4), 100, 100)
    # The quad spans x, y ∈ [−1, 1] m at z = 2 m: pixels 49.5 ± 50, the whole image.
    assert np.all(out.triangle >= 0)
    np.testing.assert_allclose(out.depth, 2.0, atol=1e-5)
    assert tuple(out.image[10, 10]) == (255, 0, 0) and tuple(out.image[90, 90]) == (0, 0, 255)
    assert tuple(out.image[10, 90]) == (0, 0, 0)
    big = tmp_path / "big" / "q.obj"
    scale_obj(tmp_path / "q.obj", big, 3.0)
    out3 = MeshRenderer(read_obj(big)).render(K, np.eye(4), 100, 100)
    np.testing.assert_allclose(out3.depth, 6.0, atol=1e-5)
    assert np.array_equal(out3.image, out.image)       # scaled about the camera: the same picture


def test_tags_file_errors(tmp_path):
    p = tmp_path / "tags.json"
    p.write_text(json.dumps({"tags": [{"id": 600, "corners": [[0, 0, 0]] * 4}]}))
    with pytest.raises(ValueError, match="id 600 is not a tag36h11 id"):
        read_tags_file(p)
    p.write_text(json.dumps({"tags": [{"id": 1, "corners": [[0, 0, 0]] * 3}]}))
    with pytest.raises(ValueError, match="4 points"):
        read_tags_file(p)
    p.write_text(json.dumps({"tags": [{"id": 1, "center": [0, 0, 1], "normal": [1, 0, 0], "size": 0.2}]}))
    t = read_tags_file(p)[1]
    assert t.corners is None and t.points().shape == (1, 3) and t.size == 0.2


# ---- on the synthetic scene -------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene(sim_capture, tmp_path_factory):
    """The capture session, its true calibration (world = the room), and its mesh scaled by
    2.5 (photogrammetry scale is arbitrary) with the matching ground truth."""
    root = tmp_path_factory.mktemp("align")
    cal = truth_calibration(sim_capture)
    (root / "calibration.json").write_text(json.dumps(cal))
    mesh = scale_obj(sim_capture / "photogrammetry" / "lab" / "lab.obj", root / "mesh" / "lab.obj", 2.5)
    gt = json.loads((sim_capture / "ground_truth" / "photogrammetry.json").read_text())
    M = np.array(gt["mesh_from_world"])
    M[:3] *= 2.5
    truth = root / "truth" / "ground_truth"
    truth.mkdir(parents=True)
    (truth / "cameras.json").write_text((sim_capture / "ground_truth" / "cameras.json").read_text())
    (truth / "photogrammetry.json").write_text(json.dumps({"mesh_from_world": M.tolist(), "scale": gt["scale"] * 2.5}))
    tags = json.loads((sim_capture / "ground_truth" / "tags.json").read_text())
    for t in tags["tags"]:
        t["corners_mesh"] = (np.array(t["corners_mesh"]) * 2.5).tolist()
    (root / "tags.json").write_text(json.dumps(tags))
    return {"session": sim_capture, "root": root, "calibration": root / "calibration.json", "mesh": mesh,
            "truth": root / "truth", "tags": root / "tags.json", "tags_true": tags["tags"]}


def test_tags_found_on_the_mesh_match_their_true_corners(scene):
    found = find_tags_in_mesh(MeshRenderer(read_obj(scene["mesh"])))
    truth = {t["id"]: np.array(t["corners_mesh"]) for t in scene["tags_true"]}
    # Tag 4 hangs behind the shelf: from the room's centre only its top edge shows.
    assert set(found) == set(truth) - {4}
    for i, t in found.items():
        err_mm = np.linalg.norm(t.corners - truth[i], axis=1).max() / 2.5 * 1e3
        assert err_mm < 1.0, (i, err_mm)
        assert t.size / 2.5 == pytest.approx(0.3, abs=1e-3)


def test_align_command_on_the_synthetic_scene(scene, tmp_path, capsys):
    out = tmp_path / "aligned"
    rc = align_main(["apriltag", str(scene["session"]), "--mesh", str(scene["mesh"]), "--calibration",
                     str(scene["calibration"]), "--tag-size", "0.3", "--out", str(out)])
    assert rc == 0
    e = alignment_errors(out / "align.json", scene["truth"], json.loads(scene["calibration"].read_text()))
    # Tags triangulated across the rig: a fifth of the 5 mm / 0.1 % goal that one camera's range
    # to each tag ('both', below) only just meets.
    assert e["rotation_deg"] < 0.02 and e["translation_mm"] < 2 and abs(e["scale_pct"]) < 0.02, e
    al = json.loads((out / "align.json").read_text())
    assert al["scale_mesh_units_per_m"] == pytest.approx(2.5 * 0.99905, rel=1e-3)
    assert {t["id"] for t in al["tags"]} == {0, 1, 2, 3, 5, 6, 7}
    # The rewritten calibration puts each camera in the mesh's frame (metres): a tag's corners on
    # the metric mesh land where the old pose put the tag's true corners.
    new = {c["name"]: np.array(c["world_to_camera"]) for c in json.loads((out / "calibration.json").read_text())["cameras"]}
    old = {c["name"]: np.array(c["world_to_camera"]) for c in json.loads(scene["calibration"].read_text())["cameras"]}
    t = scene["tags_true"][0]
    for cam in new:
        a = transform_points(new[cam], np.array(t["corners_mesh"]) / al["scale_mesh_units_per_m"])
        b = transform_points(old[cam], np.array(t["corners_world"]))
        assert np.abs(a - b).max() < 0.01
    ext = np.load(out / "camera_pose" / "extrinsics" / "extrinsics_aligned.npy")
    np.testing.assert_allclose(ext[0], new["cam0"])
    metric = read_obj(out / "mesh" / "lab.obj")
    assert metric.extent == pytest.approx(read_obj(scene["mesh"]).extent / al["scale_mesh_units_per_m"], rel=1e-6)
    for cam in new:
        assert (out / f"overlay_{cam}.png").stat().st_size > 10_000
    assert "tags used" in capsys.readouterr().out


def test_pnp_depth_and_icp_variants_against_truth(scene, tmp_path):
    """Every variant meets the goal on this scene (docs/accuracy.md has the figures); depth alone
    sees only the tags within the depth camera's range."""
    cal = json.loads(scene["calibration"].read_text())
    from align.apriltag import AlignConfig, align_session, write_alignment
    for corners, icp in (("pnp", False), ("depth", True)):
        cfg = AlignConfig(corners=corners, tag_size_m=0.3 if corners == "pnp" else None, icp=icp)
        try:
            res = align_session(scene["session"], scene["mesh"], scene["calibration"], tags_file=scene["tags"], config=cfg)
        except AlignError as e:
            assert corners == "depth" and "at least 3" in str(e)
            continue
        w = write_alignment(res, tmp_path / f"{corners}_{icp}", session_path=scene["session"], mesh_path=scene["mesh"],
                            calibration=cal, overlays=False)
        e = alignment_errors(w["align"], scene["truth"], cal)
        assert e["rotation_deg"] < 0.1 and e["translation_mm"] < 6 and abs(e["scale_pct"]) < 0.1, (corners, icp, e)


def test_metric_mesh_with_no_scale(scene, tmp_path):
    gt_scale = json.loads((scene["truth"] / "ground_truth" / "photogrammetry.json").read_text())["scale"]
    metric = scale_obj(scene["mesh"], tmp_path / "metric" / "lab.obj", 1 / gt_scale)
    tags = json.loads(scene["tags"].read_text())
    for t in tags["tags"]:
        t["corners_mesh"] = (np.array(t["corners_mesh"]) / gt_scale).tolist()
    (tmp_path / "tags.json").write_text(json.dumps(tags))
    out = tmp_path / "out"
    assert align_main(["apriltag", str(scene["session"]), "--mesh", str(metric), "--tags", str(tmp_path / "tags.json"),
                       "--calibration", str(scene["calibration"]), "--tag-size", "0.3", "--corners", "both",
                       "--no-scale", "--no-icp", "--no-overlays", "--out", str(out)]) == 0
    al = json.loads((out / "align.json").read_text())
    assert al["scale_mesh_units_per_m"] == 1.0


@pytest.mark.parametrize("case", ["two tags", "collinear", "unknown id", "no tag size", "no calibration"])
def test_align_errors_are_one_line(scene, tmp_path, capsys, case):
    tags = json.loads(scene["tags"].read_text())
    args = ["--tags", str(tmp_path / "tags.json"), "--calibration", str(scene["calibration"]),
            "--tag-size", "0.3", "--corners", "both"]
    if case == "two tags":
        tags["tags"] = [t for t in tags["tags"] if t["id"] in (0, 1)]
        expect = "only 2 tag"
    elif case == "collinear":
        for k, t in enumerate(tags["tags"]):              # every tag's centre on one line
            c = np.array(t["corners_mesh"])
            t["corners_mesh"] = (c - c.mean(0) + [k * 1.0, 0, 0]).tolist()
        expect = "one line"
    elif case == "unknown id":
        tags["tags"][0]["id"] = 9999
        expect = "id 9999 is not a tag36h11 id"
    elif case == "no tag size":
        args = args[:4] + ["--corners", "pnp"]
        expect = "need the tag size"
    else:
        args = ["--tags", str(tmp_path / "tags.json"), "--calibration", str(tmp_path / "nothing.json")]
        expect = "nothing.json: no calibration"
    (tmp_path / "tags.json").write_text(json.dumps(tags))
    rc = align_main(["apriltag", str(scene["session"]), "--mesh", str(scene["mesh"]), *args, "--no-icp",
                     "--no-overlays", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("station-align: error:")]
    assert rc == 2 and errors == err[-1:] and expect in errors[0], err      # progress bars come before
    assert not (tmp_path / "out" / "align.json").exists()
