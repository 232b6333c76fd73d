"""The procedural object set: sizes, categories, shape / colour groups, determinism, OBJ round trip, rendering."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

from thor2exp.errors import ConfigError
from thor2exp.render import (
    CATEGORIES,
    ObjectSetParams,
    Renderer,
    ViewSphereParams,
    load_mesh_manifest,
    load_object_set,
    procedural_objects,
    sphere_camera,
    write_object_set,
)
from thor2exp.render.procedural import PALETTE


@pytest.fixture(scope="module")
def objs():
    return procedural_objects(0)


def test_set_size_categories_and_extents(objs):
    assert len(objs) >= 12
    assert len({o.name for o in objs}) == len(objs)
    assert {o.category for o in objs} == set(CATEGORIES)
    for o in objs:
        ext = o.mesh.extent
        assert 0.05 <= ext.max() <= 0.28, (o.name, ext)
        assert ext.min() > 0.01, (o.name, ext)
        lo, hi = o.mesh.bounds
        np.testing.assert_allclose(lo + hi, 0.0, atol=1e-12)  # bounding-box centre at the origin
        assert o.hpr == (0.0, 0.0, 0.0) and o.scale == 1.0 and o.path is None


def test_outward_orientation_of_convex_objects(objs):
    for o in objs:
        if o.info["shape_group"] not in ("can", "ball", "cereal_box"):
            continue
        V, T = o.mesh.vertices, o.mesh.triangles
        n = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
        c = V[T].mean(1)
        assert np.mean(np.einsum("ij,ij->i", n, c) > 0) > 0.99, o.name


def test_shape_groups_share_geometry_colour_groups_share_colour(objs):
    shape = defaultdict(list)
    colour = defaultdict(list)
    for o in objs:
        shape[o.info["shape_group"]].append(o)
        colour[o.info["colour_group"]].append(o)
    multi_shape = {k: v for k, v in shape.items() if len(v) > 1}
    multi_colour = {k: v for k, v in colour.items() if len(v) > 1}
    assert len(multi_shape) >= 3 and len(multi_colour) >= 2
    for group in multi_shape.values():
        ref = group[0].mesh
        means = []
        for o in group:
            np.testing.assert_array_equal(o.mesh.vertices, ref.vertices)  # only colour can separate them
            np.testing.assert_array_equal(o.mesh.triangles, ref.triangles)
            means.append(o.mesh.texture.reshape(-1, 3).mean(0))
        for i in range(len(means)):
            for j in range(i + 1, len(means)):
                assert np.abs(means[i] - means[j]).max() > 40, [o.name for o in group]
    for name, group in multi_colour.items():
        base = np.asarray(PALETTE[name], float)
        assert len({o.info["shape_group"] for o in group}) == len(group)  # only shape can separate them
        for o in group:
            tex = o.mesh.texture.reshape(-1, 3).astype(float)
            share = np.mean(np.abs(tex - base).max(1) < 40)  # a good part of the surface is the group colour
            assert share > 0.3, (o.name, share)


def test_deterministic_from_seed(objs):
    again = procedural_objects(0)
    other = procedural_objects(1)
    assert [o.mesh.content_hash() for o in again] == [o.mesh.content_hash() for o in objs]
    assert [o.name for o in other] == [o.name for o in objs]
    assert all(a.mesh.content_hash() != b.mesh.content_hash() for a, b in zip(objs, other))


def test_write_object_set_round_trip(tmp_path, objs):
    written = write_object_set(tmp_path / "set", seed=0)
    assert [o.name for o in written] == [o.name for o in objs]
    loaded = load_mesh_manifest(tmp_path / "set" / "manifest.yaml")
    assert [(o.name, o.category) for o in loaded] == [(o.name, o.category) for o in objs]
    for a, b in zip(objs, loaded):
        m = b.load()
        np.testing.assert_allclose(m.vertices, a.mesh.vertices, atol=1e-7)
        np.testing.assert_array_equal(m.triangles, a.mesh.triangles)
        np.testing.assert_allclose(m.uvs, a.mesh.uvs, atol=1e-7)
        np.testing.assert_array_equal(m.texture, a.mesh.texture)
    params = ObjectSetParams(source="manifest", manifest="set/manifest.yaml", include=("mug_blue", "can_red"))
    sub = load_object_set(params, base_dir=tmp_path)
    assert [o.name for o in sub] == ["mug_blue", "can_red"]
    with pytest.raises(ConfigError, match="unknown object"):
        load_object_set(ObjectSetParams(include=("unicorn",)))


def test_every_object_renders_in_its_colour(objs):
    K = ViewSphereParams(width=80, height=60).intrinsics
    for o in objs:
        r = Renderer([(o.mesh, o.pose, 1)], nthreads=1)
        res = r.render(sphere_camera(30, 60, 1.5, K))
        hit = res.instance == 1
        assert hit.sum() >= 6, o.name
        assert np.all(np.abs(res.depth[hit] - 1.5) < 0.15)
        tex_mean = o.mesh.texture.reshape(-1, 3).mean(0)
        assert np.abs(res.rgb[hit].mean(0) - tex_mean).max() < 80, o.name
