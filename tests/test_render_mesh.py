"""Meshes: OBJ/MTL reading and writing, validation errors, HPR conventions, manifests, the shared meshes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from thor2exp.errors import DatasetError
from thor2exp.render import (
    ObjectSpec,
    TexturedMesh,
    hpr_matrix,
    load_mesh_manifest,
    load_textured_obj,
    object_pose,
    write_mesh_manifest,
    write_textured_obj,
)
from thor2exp.render.mesh import encode_textured_obj, mesh_files_hash


def _quad_mesh() -> TexturedMesh:
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float64) * 0.1
    t = np.array([[0, 1, 2], [0, 2, 3]])
    st = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float32)
    tex = np.zeros((4, 8, 3), np.uint8)
    tex[:, :4] = (255, 0, 0)
    tex[:, 4:] = (0, 0, 255)
    return TexturedMesh(v, t, st[t], tex, "quad")


def _write_obj(folder, obj_text, mtl_text="newmtl m\nmap_Kd tex.png\n", tex=True, mtl_name="textured.obj.mtl"):
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "textured.obj").write_text(obj_text)
    if mtl_text is not None:
        (folder / mtl_name).write_text(mtl_text)
    if tex:
        img = np.zeros((2, 2, 3), np.uint8)
        img[0, 0] = (0, 0, 255)  # BGR red at the top-left
        cv2.imwrite(str(folder / "tex.png"), img)
    return folder / "textured.obj"


OBJ_QUAD = """mtllib textured.obj.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
f 1/1 2/2 3/3 4/4
"""


def test_round_trip_writer_reader(tmp_path):
    m = _quad_mesh()
    p = write_textured_obj(m, tmp_path / "quad")
    assert sorted(x.name for x in (tmp_path / "quad").iterdir()) == ["texture_map.png", "textured.mtl", "textured.obj"]
    back = load_textured_obj(p)
    np.testing.assert_allclose(back.vertices, m.vertices, atol=1e-7)
    np.testing.assert_array_equal(back.triangles, m.triangles)
    np.testing.assert_allclose(back.uvs, m.uvs, atol=1e-7)
    np.testing.assert_array_equal(back.texture, m.texture)  # RGB order survives the BGR file format
    # deterministic bytes, and re-writing identical content touches nothing
    mt = {f.name: f.stat().st_mtime_ns for f in (tmp_path / "quad").iterdir()}
    write_textured_obj(m, tmp_path / "quad")
    assert {f.name: f.stat().st_mtime_ns for f in (tmp_path / "quad").iterdir()} == mt
    assert encode_textured_obj(m) == encode_textured_obj(_quad_mesh())


def test_polygon_fan_and_negative_indices_and_uv_per_corner(tmp_path):
    text = OBJ_QUAD.replace("f 1/1 2/2 3/3 4/4", "f -4/-4 -3/-3 -2/-2 -1/-1")
    m = load_textured_obj(_write_obj(tmp_path / "a", text))
    assert m.triangles.tolist() == [[0, 1, 2], [0, 2, 3]]
    np.testing.assert_allclose(m.uvs[1], [[0, 0], [1, 1], [0, 1]])
    assert m.texture.shape == (2, 2, 3) and tuple(m.texture[0, 0]) == (255, 0, 0)


def test_untextured_materials_become_a_palette(tmp_path):
    obj = ("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nusemtl green\nf 1 2 3\nusemtl red\nf 2 4 3\n")
    mtl = "newmtl red\nKd 1 0 0\nnewmtl green\nKd 0 1 0\n"
    m = load_textured_obj(_write_obj(tmp_path / "p", obj, mtl, tex=False, mtl_name="m.mtl"))
    from thor2exp.render.raycast import sample_texture_bilinear

    c = sample_texture_bilinear(m.texture, m.uvs[:, 0, :])
    np.testing.assert_allclose(c, [[0, 255, 0], [255, 0, 0]])


@pytest.mark.parametrize("case", ["no_obj", "no_mtl", "no_tex", "bad_tex", "bad_vertex", "bad_index", "no_faces",
                                  "no_mtllib", "no_vt"])
def test_missing_or_corrupt_files_name_the_file(tmp_path, case):
    d = tmp_path / case
    if case == "no_obj":
        target = d / "textured.obj"
    elif case == "no_mtl":
        target = _write_obj(d, OBJ_QUAD, mtl_text=None)
        target = d / "textured.obj.mtl"
    elif case == "no_tex":
        _write_obj(d, OBJ_QUAD, tex=False)
        target = d / "tex.png"
    elif case == "bad_tex":
        _write_obj(d, OBJ_QUAD, tex=False)
        (d / "tex.png").write_bytes(b"this is not a png")
        target = d / "tex.png"
    elif case == "bad_vertex":
        target = _write_obj(d, OBJ_QUAD.replace("v 1 1 0", "v 1 abc 0"))
    elif case == "bad_index":
        target = _write_obj(d, OBJ_QUAD.replace("f 1/1 2/2 3/3 4/4", "f 1/1 2/2 9/3"))
    elif case == "no_faces":
        target = _write_obj(d, OBJ_QUAD.replace("f 1/1 2/2 3/3 4/4", ""))
    elif case == "no_mtllib":
        target = _write_obj(d, OBJ_QUAD.replace("mtllib textured.obj.mtl", ""))
    else:
        target = _write_obj(d, OBJ_QUAD.replace("f 1/1 2/2 3/3 4/4", "f 1 2 3"))
    obj = d / "textured.obj"
    with pytest.raises(DatasetError) as ei:
        load_textured_obj(obj)
    assert ei.value.path == str(target.resolve()) or ei.value.path == str(target)
    assert str(target.name) in str(ei.value)


def test_hpr_conventions():
    ex, ey, ez = np.eye(3)
    np.testing.assert_allclose(hpr_matrix(90, 0, 0) @ ex, ey, atol=1e-12)  # H about Z: +X -> +Y
    np.testing.assert_allclose(hpr_matrix(0, 90, 0) @ ey, ez, atol=1e-12)  # P about X: +Y -> +Z
    np.testing.assert_allclose(hpr_matrix(0, 0, 90) @ ez, ex, atol=1e-12)  # R about Y: +Z -> +X
    # order: roll first, then pitch, then heading (Panda3D compose_matrix); differs from other orders
    h, p, r = 23.0, -41.0, 67.0
    ref = Rotation.from_euler("ZXY", [h, p, r], degrees=True).as_matrix()  # intrinsic = Rz @ Rx @ Ry
    np.testing.assert_allclose(hpr_matrix(h, p, r), ref, atol=1e-12)
    other = Rotation.from_euler("YXZ", [r, p, h], degrees=True).as_matrix()
    assert not np.allclose(hpr_matrix(h, p, r), other, atol=1e-3)
    R = hpr_matrix(h, p, r)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    pose = object_pose((90, 0, 0), scale=2.0, translation=(1, 2, 3))
    np.testing.assert_allclose(pose @ [1, 0, 0, 1], [1, 4, 3, 1], atol=1e-12)


def test_manifest_round_trip_and_errors(tmp_path):
    obj = write_textured_obj(_quad_mesh(), tmp_path / "meshes" / "quad")
    spec = ObjectSpec("quad", "tools", None, (10, 20, 30), 1.5, obj)
    man = write_mesh_manifest([spec], tmp_path / "manifest.yaml")
    (back,) = load_mesh_manifest(man)
    assert back.name == "quad" and back.category == "tools" and back.hpr == (10.0, 20.0, 30.0) and back.scale == 1.5
    assert back.path == obj.resolve()
    np.testing.assert_allclose(back.load().vertices, _quad_mesh().vertices, atol=1e-7)

    bad = tmp_path / "bad.yaml"
    bad.write_text("objects:\n  - {name: quad, path: meshes/quad/textured.obj, colour: red}\n")
    with pytest.raises(DatasetError, match="colour") as ei:
        load_mesh_manifest(bad)
    assert ei.value.path == str(bad)
    bad.write_text("objects:\n  - {name: quad, path: meshes/nope/textured.obj}\n")
    with pytest.raises(DatasetError, match="missing mesh file") as ei:
        load_mesh_manifest(bad)
    assert ei.value.path.endswith("nope/textured.obj")
    bad.write_text("objects:\n  - {name: 'a b', path: meshes/quad/textured.obj}\n")
    with pytest.raises(DatasetError, match="name"):
        load_mesh_manifest(bad)
    bad.write_text("objects: [1, 2\n")
    with pytest.raises(DatasetError, match="invalid YAML"):
        load_mesh_manifest(bad)


def test_mesh_files_hash_tracks_content(tmp_path):
    p = write_textured_obj(_quad_mesh(), tmp_path / "q")
    h1 = mesh_files_hash(p)
    tex = np.array(_quad_mesh().texture)
    tex[0, 0] = 7
    m2 = TexturedMesh(_quad_mesh().vertices, _quad_mesh().triangles, _quad_mesh().uvs, tex)
    write_textured_obj(m2, tmp_path / "q")
    assert mesh_files_hash(p) != h1


def test_shared_meshes_load_like_open3d_and_render(shared_meshes):
    import open3d as o3d

    from thor2exp.render import Renderer, ViewSphereParams, sphere_camera

    K = ViewSphereParams(width=80, height=60).intrinsics
    objs = sorted(shared_meshes.glob("*/textured.obj"))
    assert objs
    for obj in objs:
        m = load_textured_obj(obj)
        ref = o3d.io.read_triangle_mesh(str(obj), enable_post_processing=False)
        rv = np.asarray(ref.vertices)[np.asarray(ref.triangles)]
        np.testing.assert_allclose(m.vertices[m.triangles], rv, atol=1e-9)  # same corners, same order
        np.testing.assert_allclose(m.uvs, np.asarray(ref.triangle_uvs).reshape(-1, 3, 2), atol=1e-6)
        assert m.texture.dtype == np.uint8 and m.texture.shape[2] == 3
        assert 0.02 < float(m.extent.max()) < 0.3  # metres
        r = Renderer([(m, np.eye(4), 5)], nthreads=1)
        res = r.render(sphere_camera(30, 60, 1.5, K))
        hit = res.instance == 5
        assert hit.sum() > 5
        assert np.all((res.depth[hit] > 1.5 - 0.2) & (res.depth[hit] < 1.5 + 0.2))
        assert np.all(res.depth[~hit] == 0)
        assert res.rgb[hit].astype(int).sum() > 0


def test_shared_meshes_manifest_in_conf(shared_meshes):
    from pathlib import Path

    from conftest import DEFAULT_SHARED

    import yaml

    man = Path(__file__).resolve().parents[1] / "conf" / "render" / "manifests" / "shared_meshes.yaml"
    # the manifest points at the default location (<repo>/../shared); compare mesh paths by name so that a
    # THOR2EXP_SHARED copy elsewhere is checked too (load_mesh_manifest itself needs the files where it points)
    listed = {Path(o["path"]) for o in yaml.safe_load(man.read_text())["objects"]}
    have = {p.relative_to(shared_meshes) for p in shared_meshes.glob("*/textured.obj")}
    assert listed and listed <= have
    if shared_meshes.resolve() == (DEFAULT_SHARED / "assets" / "meshes").resolve():
        specs = load_mesh_manifest(man)
        assert {s.path.resolve() for s in specs} <= {p.resolve() for p in shared_meshes.glob("*/textured.obj")}
        assert all(s.path.is_file() for s in specs)
