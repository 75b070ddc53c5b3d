"""geometry/: the mesh type's texture coordinates, OBJ round trip, the ray-caster's two texture
lookups, and that it imports no other package of the station."""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from geometry.mesh import Mesh, Texture, image_uvs, obj_uvs
from geometry.obj import read_obj, write_obj
from geometry.raycast import MeshRenderer

REPO = Path(__file__).resolve().parents[2]
OURS = {"align", "calibrate", "capture", "gui", "process", "sim", "bench", "tests"}


def test_geometry_imports_no_other_station_package():
    found = []
    for path in sorted((REPO / "geometry").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
            found += [f"{path.relative_to(REPO)}: {n}" for n in names if n.split(".")[0] in OURS]
    assert found == []


def test_image_uvs_give_back_the_float32_coordinates_bit_for_bit():
    rng = np.random.default_rng(3)
    uv = np.concatenate([rng.random((1000, 3, 2)), np.linspace(0, 1, 6).reshape(1, 3, 2)]).astype(np.float32)
    back = image_uvs(obj_uvs(uv))
    assert back.dtype == np.float32 and np.array_equal(back, uv)
    np.testing.assert_allclose(obj_uvs(uv)[..., 1], 1.0 - uv[..., 1].astype(np.float64), rtol=0, atol=0)


def _quad(texture: Texture) -> Mesh:
    """A 2 m × 1 m quad in the z = 3 plane, facing a camera at the origin, its texture upright."""
    V = np.array([[-1.0, -0.5, 3.0], [1.0, -0.5, 3.0], [1.0, 0.5, 3.0], [-1.0, 0.5, 3.0]])
    T = np.array([[0, 2, 1], [0, 3, 2]])
    uv_image = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)[T]      # v down the image
    return Mesh(V, T, uvs=obj_uvs(uv_image), material=np.zeros(2, np.int32), textures=[texture])


def test_obj_round_trip_and_both_lookups_see_the_texture_where_it_is(tmp_path):
    image = np.zeros((64, 128, 3), np.uint8)
    image[:32, :, 2] = 255                                   # top half red (BGR), bottom half blue
    image[32:, :, 0] = 255
    mesh = _quad(Texture(image, texel_m=2.0 / 128, name="q"))
    back = read_obj(write_obj(tmp_path / "q.obj", mesh))
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=5e-7)
    assert np.array_equal(back.triangles, mesh.triangles) and back.textured
    # the atlas pads by 2 px: the read coordinates land on the same texels
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    r = MeshRenderer(back).render(K, np.eye(4), 160, 120)
    # the quad spans x ∈ ±1 m, y ∈ ±0.5 m at z = 3: pixels 80 ± 33, 60 ± 16; y down is v down
    assert (r.triangle[45:58, 50:110] >= 0).all() and (r.triangle[:40] < 0).all()
    assert (r.image[47:57, 50:110, 2] > 200).all() and (r.image[47:57, 50:110, 0] < 50).all()   # red on top
    assert (r.image[63:73, 50:110, 0] > 200).all() and (r.image[63:73, 50:110, 2] < 50).all()   # blue below
    np.testing.assert_allclose(r.depth[r.triangle >= 0], 3.0, atol=1e-5)
    # the mip-mapped lookup of the generated mesh agrees at a footprint of one texel
    mip = MeshRenderer(mesh, mipmaps=True)
    rays = np.array([[0.0, -0.1, 1.0], [0.0, 0.1, 1.0], [0.0, 5.0, 1.0]])          # up, down, a miss
    hits = mip.cast_camera(np.eye(4), rays)
    alb = mip.albedo(hits, np.full(3, 2.0 / 128, np.float32))      # in the texture's order, BGR
    np.testing.assert_allclose(alb[0], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(alb[1], [1, 0, 0], atol=1e-6)
    assert hits.triangle[2] == -1 and not alb[2].any()
    with pytest.raises(ValueError, match="mipmaps=True"):
        MeshRenderer(mesh).albedo(hits, np.ones(3))
