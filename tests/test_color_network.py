"""The Mapper colour network: cover (A4), Kepler-Mapper equality, nerve, Δ (A9), 256³ membership (A8), artifact."""

from __future__ import annotations

import json
import os
import math

import numpy as np
import pytest

from thor2exp.color import ColorNetwork, ColorNetworkParams, get_or_build
from thor2exp.color.lab import hyab, index_rgb, lens, rgb_index, srgb_grid, srgb_to_lab
from thor2exp.color.membership import MembershipModel, colour_sets, state_words
from thor2exp.color.mapper import cluster_cover, fit_cover, make_nodes, nerve_edges, similarity_matrix
from thor2exp.color.params import params_key
from thor2exp.color.search import max_nn_hyab
from thor2exp.testing.color import SMALL_PARAMS, small_network
from thor2exp.errors import ConfigError, DatasetError


@pytest.fixture(scope="module")
def cache_root(tmp_path_factory):
    return tmp_path_factory.mktemp("colornet")


@pytest.fixture(scope="module")
def net(cache_root) -> ColorNetwork:
    return small_network(cache_root)


@pytest.fixture(scope="module")
def grid_stage():
    """Grid-level Mapper pieces for the 8³ grid (no 256³ membership): cheap to recompute."""
    p = SMALL_PARAMS
    grid = srgb_grid(p.grid_levels)
    lab = srgb_to_lab(grid)
    ln = lens(lab, p.xi, p.hue_mode)
    eps = p.eps_factor * max_nn_hyab(lab)
    cover = fit_cover(ln, p)
    in_cube = cover.contains(ln)
    clusters = cluster_cover(lab, in_cube, eps, p.min_samples)
    nodes = make_nodes(clusters, grid.shape[0], p.redundant)
    return dict(grid=grid, lab=lab, lens=ln, eps=eps, cover=cover, in_cube=in_cube, clusters=clusters, nodes=nodes)


# ---- cover and Kepler-Mapper equality ----------------------------------------------------------------------


def test_cover_numbers_match_spec_a4():
    p = ColorNetworkParams()  # n = 32
    ln = lens(srgb_to_lab(srgb_grid(p.grid_levels)), p.xi, p.hue_mode)
    cover = fit_cover(ln, p)
    assert cover.bounds[1, 0] == pytest.approx(133.81, abs=0.01)
    np.testing.assert_allclose(cover.centers[::8, 0], [22.30, 66.90, 111.51], atol=0.01)
    assert cover.radius[0] == pytest.approx(24.78, abs=0.01)
    assert math.degrees(cover.radius[1]) == pytest.approx(30.0, abs=0.1)
    hue_centres = np.degrees(cover.centers[:8, 1])
    np.testing.assert_allclose(np.diff(hue_centres), 45.0, atol=0.1)
    # ξ = π/8 is a half-interval shift: the intervals are centred on the a*/b* axes and diagonals
    np.testing.assert_allclose(hue_centres - math.degrees(p.xi), np.arange(8) * 45.0, atol=0.2)


def test_cover_membership_equals_kmapper_cover(grid_stage):
    import kmapper as km

    ln = grid_stage["lens"]
    kc = km.Cover(n_cubes=[3, 8], perc_overlap=[0.10, 0.25])
    data = np.c_[np.arange(ln.shape[0]), ln]
    centers = kc.fit(data)
    assert len(centers) == 24
    for i, c in enumerate(centers):
        expect = np.sort(kc.transform_single(data, c)[:, 0].astype(int))
        np.testing.assert_array_equal(np.flatnonzero(grid_stage["in_cube"][:, i]), expect)


def test_nodes_and_nerve_equal_kepler_mapper_map(grid_stage):
    import kmapper as km
    from sklearn.cluster import DBSCAN

    lab, eps = grid_stage["lab"], grid_stage["eps"]
    dense = hyab(lab[:, None, :], lab[None, :, :])
    graph = km.KeplerMapper(verbose=0).map(
        grid_stage["lens"], dense, clusterer=DBSCAN(eps=eps, min_samples=3, metric="precomputed"),
        cover=km.Cover(n_cubes=[3, 8], perc_overlap=[0.10, 0.25]), precomputed=True, remove_duplicate_nodes=True)
    theirs = {frozenset(v) for v in graph["nodes"].values()}
    members = grid_stage["nodes"].members
    ours = {frozenset(m.tolist()) for m in members}
    assert len(ours) == len(members) > 5
    assert ours == theirs
    k_edges = {frozenset((frozenset(graph["nodes"][a]), frozenset(graph["nodes"][b])))
               for a, links in graph["links"].items() for b in links}
    e = nerve_edges(members, lab.shape[0])
    o_edges = {frozenset((frozenset(members[a].tolist()), frozenset(members[b].tolist()))) for a, b in e}
    assert o_edges == k_edges and len(o_edges) > 5


def test_sparse_dbscan_equals_dense_on_a_cube(grid_stage):
    from sklearn.cluster import DBSCAN

    from thor2exp.color.mapper import cluster_cube

    lab, eps = grid_stage["lab"], grid_stage["eps"]
    for cc in grid_stage["clusters"][:6]:
        if cc.points.size < 3:
            continue
        sub = lab[cc.points]
        dense = DBSCAN(eps=eps, min_samples=3, metric="precomputed").fit(hyab(sub[:, None], sub[None]))
        labels, core = cluster_cube(sub, eps, 3)
        np.testing.assert_array_equal(labels, dense.labels_)
        np.testing.assert_array_equal(np.flatnonzero(core), dense.core_sample_indices_)


def test_redundant_modes(grid_stage):
    cl, n = grid_stage["clusters"], grid_stage["grid"].shape[0]
    none = make_nodes(cl, n, "none")
    dup = make_nodes(cl, n, "duplicates")
    sub = make_nodes(cl, n, "subsets")
    assert len(none.members) >= len(dup.members) >= len(sub.members)
    sets = [set(m.tolist()) for m in sub.members]
    assert not any(a < b for a in sets for b in sets)  # no strict subsets remain
    assert len({frozenset(s) for s in sets}) == len(sets)
    # every raw cluster maps to a node containing all its colours
    for r, node in enumerate(sub.raw_to_node):
        cube, lab_ = sub.raw_cube[r], sub.raw_label[r]
        cc = cl[cube]
        assert set(cc.points[cc.labels == lab_].tolist()) <= sets[node]


# ---- the built network -------------------------------------------------------------------------------------


def test_summary_numbers(net):
    assert 10 <= net.n_regions <= 40
    assert net.mean_lab.shape == (net.n_regions, 3) and net.mean_rgb.dtype == np.uint8
    assert net.edges.shape[1] == 2 and np.all(net.edges[:, 0] < net.edges[:, 1])
    assert net.edge_kind.sum() >= 1  # the cyclic hue edges (A7)
    assert net.coverage > 0.99
    assert net.key == params_key(SMALL_PARAMS)
    assert net.eps == pytest.approx(1.1 * max_nn_hyab(srgb_to_lab(srgb_grid(8))))


def test_delta_properties(net):
    d = net.delta
    assert d.shape == (net.n_regions,) * 2 and d.dtype == np.float64
    np.testing.assert_array_equal(d, d.T)
    np.testing.assert_array_equal(np.diag(d), 1.0)
    assert np.all((d > 0) & (d <= 1) | (d == 0))
    off = d[~np.eye(net.n_regions, dtype=bool)]
    assert np.all(off < 1)
    # an edge's δ is at least 1 / (1 + its weight) (the path may be shorter)
    for (u, v), w in zip(net.edges, net.edge_weight):
        assert d[u, v] >= 1.0 / (1.0 + w) - 1e-12
        assert w == pytest.approx(hyab(net.mean_lab[u], net.mean_lab[v]))


def test_similarity_matrix_disconnected_pairs_are_zero():
    edges = np.array([[0, 1], [2, 3]])
    d = similarity_matrix(5, edges, np.array([1.0, 3.0]))
    np.testing.assert_allclose(d[0, 1], 0.5)
    np.testing.assert_allclose(d[2, 3], 0.25)
    assert d[0, 2] == 0 and d[4, 0] == 0 and d[4, 4] == 1


def test_mean_colours_are_cielab_means(net):
    grid_lab = srgb_to_lab(net.grid_rgb)
    for i in range(net.n_regions):
        np.testing.assert_allclose(net.mean_lab[i], grid_lab[net.members(i)].mean(axis=0))


def test_grid_colours_get_exactly_their_mapper_regions(net):
    grid = net.grid_rgb
    m = net.membership(grid)
    expect = np.zeros_like(m)
    for i in range(net.n_regions):
        expect[net.members(i), i] = True
    np.testing.assert_array_equal(m, expect)


def test_lut_equals_colour_by_colour_rule(net, rng, grid_stage):
    """The octree certificates change nothing: random colours and colours near the grid match the direct rule."""
    g = grid_stage
    model = MembershipModel(SMALL_PARAMS, g["cover"], g["clusters"], g["nodes"], g["lab"], g["eps"])
    grid_idx = set(rgb_index(g["grid"]).tolist())
    rgb = rng.integers(0, 256, (20000, 3)).astype(np.uint8)
    near = np.clip(g["grid"][rng.integers(0, g["grid"].shape[0], 5000)].astype(int)
                   + rng.integers(-3, 4, (5000, 3)), 0, 255).astype(np.uint8)
    rgb = np.concatenate([rgb, near])
    rgb = rgb[[i not in grid_idx for i in rgb_index(rgb).tolist()]]
    ref = colour_sets(model, rgb)
    table = np.zeros((ref.shape[1], net.n_regions), dtype=bool)
    for i in range(net.n_regions):
        table[:, i] = (ref[i // 64] >> np.uint64(i % 64)) & np.uint64(1) == 1
    np.testing.assert_array_equal(net.membership(rgb), table)


def test_phi_and_set_phi(net, rng):
    rgb = rng.integers(0, 256, (50000, 3)).astype(np.uint8)
    phi = net.phi(rgb)
    m = net.membership(rgb)
    assert phi.shape == (50000, net.n_regions) and phi.dtype == np.float64
    sums = phi.sum(axis=1)
    np.testing.assert_allclose(sums[m.any(axis=1)], 1.0)
    assert np.all(sums[~m.any(axis=1)] == 0)
    np.testing.assert_allclose(phi[m], (m / np.maximum(m.sum(axis=1, keepdims=True), 1))[m])
    ids = net.set_ids(rgb)
    assert ids.dtype == np.uint16
    np.testing.assert_array_equal(phi, net.set_phi[ids])
    assert not net.set_table[0].any() and np.all(net.set_phi[0] == 0)
    # coverage = share of the 256³ colours in >= 1 region
    counts = np.bincount(net.lut, minlength=net.set_table.shape[0])
    assert net.coverage == pytest.approx(counts[net.set_table.any(axis=1)].sum() / 2**24)


def test_close_colours_share_a_region_and_red_blue_do_not(net):
    # (near-neutral colours of different tints can fall into different hue cubes; on this coarse 8³ grid
    # some light bluish greys are uncovered, see docs/color.md, so the pairs here are chromatic or neutral)
    pairs = [([200, 30, 30], [205, 35, 28]), ([30, 30, 200], [28, 34, 205]), ([128, 128, 128], [134, 134, 134]),
             ([40, 160, 60], [44, 163, 58]), ([230, 200, 40], [226, 204, 44])]
    for a, b in pairs:
        m = net.membership(np.array([a, b], dtype=np.uint8))
        assert (m[0] & m[1]).any(), (a, b)
    m = net.membership(np.array([[230, 20, 20], [20, 20, 230]], dtype=np.uint8))
    assert m[0].any() and m[1].any() and not (m[0] & m[1]).any()
    p = net.phi(np.array([[230, 20, 20], [20, 20, 230]], dtype=np.uint8))
    red, blue = np.argmax(p[0]), np.argmax(p[1])
    assert net.delta[red, blue] < net.delta[red, red]


def test_membership_input_validation(net):
    with pytest.raises(ValueError, match="uint8"):
        net.phi(np.zeros((4, 3), dtype=np.float32))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        net.set_ids(np.zeros((4,), dtype=np.uint8))


# ---- artifact ----------------------------------------------------------------------------------------------


def test_save_load_round_trip_and_cache(net, tmp_path):
    path = net.save(tmp_path / "a")
    meta = json.loads((path / "meta.json").read_text())
    assert meta["key"] == net.key and meta["complete"] is True and meta["n_regions"] == net.n_regions
    back = ColorNetwork.load(path)
    assert back.params == net.params and back.key == net.key
    for name in ("delta", "mean_lab", "mean_rgb", "edges", "edge_weight", "lut", "set_table", "set_phi"):
        np.testing.assert_array_equal(getattr(back, name), getattr(net, name))
    assert back.coverage == net.coverage
    first = path.resolve()
    net.save(path)  # replacing an existing artifact works
    assert ColorNetwork.load(path).key == net.key
    # `a` is a link to its version folder; the replaced version and every temporary folder are gone
    assert path.is_symlink() and not os.path.isabs(os.readlink(path))
    assert sorted(tmp_path.glob(".*")) == [path.resolve()] and path.resolve() != first
    assert oct(path.resolve().stat().st_mode & 0o777) == "0o755"


def test_get_or_build_loads_the_cached_artifact(net, tmp_path, monkeypatch):
    net.save(tmp_path / net.key)

    def no_build(*a, **k):
        raise AssertionError("should have loaded from the cache")

    monkeypatch.setattr(ColorNetwork, "build", classmethod(no_build))
    got = get_or_build(SMALL_PARAMS, tmp_path)
    np.testing.assert_array_equal(got.lut, net.lut)


def test_corrupt_artifacts_give_dataset_errors_and_are_rebuilt(net, tmp_path, monkeypatch):
    with pytest.raises(DatasetError, match="missing"):
        ColorNetwork.load(tmp_path / "nothing")
    bad = net.save(tmp_path / net.key)
    (bad / "network.npz").write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="corrupt"):
        ColorNetwork.load(bad)
    calls = []
    monkeypatch.setattr(ColorNetwork, "build", classmethod(lambda cls, p, **k: calls.append(p) or net))
    with pytest.warns(UserWarning, match="rebuilding"):
        got = get_or_build(SMALL_PARAMS, tmp_path)
    assert calls == [SMALL_PARAMS] and got is net
    assert ColorNetwork.load(tmp_path / net.key).key == net.key  # the rebuilt one was saved


def test_two_builds_are_identical(net):
    again = small_network(workers=2)  # the k-d tree thread count does not change anything
    for name in ("delta", "mean_lab", "edges", "edge_weight", "lut", "set_table"):
        np.testing.assert_array_equal(getattr(again, name), getattr(net, name))


# ---- the app and its configs ----------------------------------------------------------------------------------

CONF = __import__("pathlib").Path(__file__).resolve().parents[1] / "conf"


def _compose(overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("colornet_app", overrides=overrides)


@pytest.mark.parametrize("variant", ["default", "grid8", "grid16", "grid64", "arctan"])
def test_every_colornet_config_composes_into_params(variant):
    from thor2exp.config import build_params

    cfg = _compose([f"colornet={variant}"])
    p = build_params(ColorNetworkParams, cfg.colornet, "colornet")
    assert cfg.plot is True and "cache_dir" in cfg
    if variant == "default":
        assert p == ColorNetworkParams()
    if variant == "grid8":
        assert p == SMALL_PARAMS


def test_app_loads_prints_and_draws(net, cache_root, tmp_path, capsys):
    from thor2exp.color.app import run_colornet

    cfg = _compose(["colornet=grid8", f"cache_dir={cache_root}", "progress=false"])
    summary = run_colornet(cfg, tmp_path / "run")
    out = capsys.readouterr().out
    assert f"{net.n_regions} regions" in out and "loaded" in out
    assert summary["loaded_from_cache"] is True and summary["key"] == net.key
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert saved["n_regions"] == net.n_regions and saved["coverage"] == pytest.approx(net.coverage)
    info = json.loads((tmp_path / "run" / "run_info.json").read_text())
    assert info["config"]["colornet"]["grid_levels"] == 8 and info["colornet_key"] == net.key
    png = tmp_path / "run" / "colornet.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20000


def test_app_rejects_bad_keys(cache_root, tmp_path):
    from thor2exp.color.app import run_colornet

    with pytest.raises(ConfigError, match="grid_levls"):
        run_colornet(_compose(["+colornet.grid_levls=8", f"cache_dir={cache_root}"]), tmp_path)
    with pytest.raises(ConfigError, match="plott"):
        run_colornet(_compose(["+plott=1", f"cache_dir={cache_root}"]), tmp_path)


# ---- parameters ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad, match", [
    (dict(grid_levels=1), "grid_levels"), (dict(eps=-1.0), "eps"), (dict(min_samples=0), "min_samples"),
    (dict(n_cubes=(3,)), "n_cubes"), (dict(perc_overlap=(0.1, 1.0)), "perc_overlap"),
    (dict(hue_mode="deg"), "hue_mode"), (dict(redundant="all"), "redundant"), (dict(extend_rule="x"), "extend_rule"),
    (dict(cyclic_edges="yes"), "cyclic_edges"),
])
def test_bad_parameters_raise_config_errors(bad, match):
    with pytest.raises(ConfigError, match=match):
        ColorNetworkParams(**bad)


def test_config_builder_names_unknown_keys():
    from thor2exp.config import build_params

    p = build_params(ColorNetworkParams, {"grid_levels": 16, "n_cubes": [3, 8], "eps": None}, "colornet")
    assert p.grid_levels == 16 and p.n_cubes == (3, 8)
    with pytest.raises(ConfigError, match="grid_level"):
        build_params(ColorNetworkParams, {"grid_level": 16}, "colornet")


def test_key_depends_on_parameters():
    assert params_key(ColorNetworkParams()) == params_key(ColorNetworkParams())
    assert params_key(ColorNetworkParams()) != params_key(ColorNetworkParams(eps=6.0))


# ---- slow: the defaults -------------------------------------------------------------------------------------


@pytest.mark.slow
def test_default_network_covers_the_colour_cube(tmp_path):
    net = ColorNetwork.build(ColorNetworkParams(), workers=2)
    assert 15 <= net.n_regions <= 60
    assert net.coverage > 0.999, net.coverage
    counts = np.bincount(net.lut, minlength=net.set_table.shape[0])
    assert counts[0] / 2**24 == pytest.approx(1 - net.coverage)
    # the LUT equals the colour-by-colour rule on random colours
    p = net.params
    grid = srgb_grid(p.grid_levels)
    lab = srgb_to_lab(grid)
    ln = lens(lab, p.xi, p.hue_mode)
    cover = fit_cover(ln, p)
    clusters = cluster_cover(lab, cover.contains(ln), net.eps, p.min_samples)
    nodes = make_nodes(clusters, grid.shape[0], p.redundant)
    model = MembershipModel(p, cover, clusters, nodes, lab, net.eps)
    rgb = index_rgb(np.random.default_rng(1).integers(0, 2**24, 200000))
    rgb = rgb[~np.isin(rgb_index(rgb), rgb_index(grid))]
    words = colour_sets(model, rgb)
    ids = net.set_ids(rgb)
    got = state_words(np.where(net.set_table[ids], np.arange(net.n_regions), -1), model.n_words)
    np.testing.assert_array_equal(got, words)
    back = ColorNetwork.load(net.save(tmp_path / net.key))
    np.testing.assert_array_equal(back.lut, net.lut)


@pytest.mark.slow
@pytest.mark.parametrize("variant", [dict(hue_mode="arctan"), dict(extend_rule="clustered"),
                                     dict(redundant="subsets", grid_levels=12), dict(cyclic_edges=False)])
def test_variants_build(variant):
    p = ColorNetworkParams(**{"grid_levels": 8, **variant})
    net = ColorNetwork.build(p)
    grid = net.grid_rgb
    m = net.membership(grid)
    for i in range(net.n_regions):
        assert m[net.members(i), i].all()
    assert net.coverage > 0.95
    if not p.cyclic_edges:
        assert net.edge_kind.sum() == 0
