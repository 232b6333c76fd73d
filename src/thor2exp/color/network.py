"""The Mapper colour network of THOR2 (paper §III-A; spec §8.1, A1–A9): regions, edges, Δ and a 256³ lookup.

The network object: :class:`ColorNetwork` (build, save / load, queries) and :func:`get_or_build` (the cache).
Parameters are in :mod:`thor2exp.color.params`, the Mapper build steps in :mod:`thor2exp.color.mapper`, the
membership lookup in :mod:`thor2exp.color.membership`.

Build steps (each a pure function of :class:`ColorNetworkParams`):

1. Colours: the sRGB sub-grid ``round(linspace(0, 255, n))³`` (A1), CIELAB D65 (A2), lens (chroma, hue + ξ) (A3).
2. Cover: Kepler-Mapper's ``Cover(n_cubes=[3, 8], perc_overlap=[0.10, 0.25])`` fitted on the grid's lens (A4);
   cube index = i_chroma · n_hue + i_hue (kmapper's ``product`` order).
3. Clustering: per cube with >= ``min_samples`` points, sklearn DBSCAN on a sparse precomputed matrix of exact
   HyAB distances <= eps (A5). One raw node per DBSCAN cluster, members = grid indices.
4. Redundant vertices (A6): ``duplicates`` (kmapper's ``remove_duplicate_nodes``) by default.
5. Nerve: an edge per pair of nodes sharing a grid colour (kmapper ``GraphNerve(min_intersection=1)``), plus the
   cyclic edges between the first and last hue intervals (A7).
6. Mean colour per node in CIELAB (A9); edge weight = HyAB of the means; Δ = 1 / (1 + shortest path), 0 when
   disconnected, unit diagonal.
7. Membership of all 256³ colours (A8): by lens into cubes, then DBSCAN's border rule against the cube's grid
   colours (see :func:`thor2exp.color.membership.build_lut`), stored as a uint16 LUT of "membership-set ids" and
   a (n_sets, n_c) table of distinct region sets (set 0 = no region).

The artifact is a folder ``<cache>/<key>/`` with ``network.npz`` (arrays, no pickle) and ``meta.json``; ``save``
makes ``<cache>/<key>`` a symbolic link to a hidden version folder beside it, swapped atomically, so that a reader
never sees the folder missing while another process replaces it.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..config import params_to_dict
from ..errors import ConfigError, DatasetError, disk_full_as_error
from ..runinfo import atomic_write_text
from .lab import N_SRGB, hyab, lab_to_srgb_uint8, lens, rgb_index, srgb_grid, srgb_to_lab
from .mapper import Cover, cluster_cover, cyclic_edges, fit_cover, make_nodes, nerve_edges, similarity_matrix
from .params import ALGORITHM_VERSION, ColorNetworkParams, Progress, default_cache_dir, params_key

log = logging.getLogger(__name__)

#: ``format`` / ``format_version`` of the artifact's ``meta.json``.
FORMAT = "thor2exp.colornet"
FORMAT_VERSION = 1


_ARRAYS = ("eps", "cover_centers", "cover_radius", "cover_bounds", "node_ptr", "node_members", "node_cubes",
           "mean_lab", "mean_rgb", "edges", "edge_kind", "edge_weight", "delta", "lut", "set_table")


class ColorNetwork:
    """A built (or loaded) Mapper colour network. Construct with :meth:`build`, :meth:`load` or
    :func:`get_or_build`; treat the arrays as read-only.

    Attributes (n_c = number of regions, n_sets = number of distinct region sets):

    * ``params`` (:class:`ColorNetworkParams`), ``key`` (str), ``eps`` (resolved DBSCAN radius, HyAB units).
    * ``delta``: (n_c, n_c) float64 Δ; ``mean_lab``: (n_c, 3) float64; ``mean_rgb``: (n_c, 3) uint8.
    * ``edges``: (n_e, 2) intp (u < v); ``edge_kind``: (n_e,) uint8 (0 nerve, 1 cyclic); ``edge_weight``:
      (n_e,) float64 HyAB between the mean colours.
    * ``members(i)``: grid indices of node i; ``grid_rgb``: (n³, 3) uint8.
    * ``lut``: (256³,) uint16 membership-set id per colour (index ``(r << 16) | (g << 8) | b``);
      ``set_table``: (n_sets, n_c) bool; ``set_phi``: (n_sets, n_c) float64 (rows sum to 1, row 0 all zero).
    * ``coverage``: fraction of the 256³ colours in >= 1 region.
    """

    def __init__(self, params: ColorNetworkParams, arrays: dict[str, np.ndarray], meta: dict[str, Any]):
        self._params = params
        self._a = arrays
        self._meta = meta
        table = arrays["set_table"]
        counts = table.sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            self._set_phi = np.where(counts[:, None] > 0, table / np.maximum(counts, 1)[:, None], 0.0)
        self._set_phi.setflags(write=False)
        set_counts = np.asarray(meta["set_counts"], dtype=np.int64)
        self._coverage = float(set_counts[counts > 0].sum() / N_SRGB)

    # ---- construction ----------------------------------------------------------------------------------------
    @classmethod
    def build(cls, params: ColorNetworkParams | None = None, progress: Progress | None = None,
              workers: int = 1) -> "ColorNetwork":
        """Build the network and its 256³ lookup from ``params`` (deterministic; ``workers`` only sets the k-d
        tree threads). The defaults take ~10-25 s on 2 (shared) cores, an 8³ grid ~4 s; ~1 GB peak memory.
        ``progress(stage, done, total)`` is called during the clustering and the membership steps."""
        from .membership import MembershipModel, build_lut

        params = params or ColorNetworkParams()
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        last = [t0]

        def lap(name: str) -> None:
            now = time.perf_counter()
            timings[name] = now - last[0]
            last[0] = now

        grid = srgb_grid(params.grid_levels)
        grid_lab = srgb_to_lab(grid)
        grid_lens = lens(grid_lab, params.xi, params.hue_mode)
        if params.eps is None:
            from .search import max_nn_hyab

            spacing = max_nn_hyab(grid_lab, workers=workers)
            eps = params.eps_factor * spacing
        else:
            spacing = None
            eps = float(params.eps)
        log.info("colornet: grid %d^3 = %d colours, eps = %.4f", params.grid_levels, grid.shape[0], eps)
        lap("grid_lab_eps")
        cover = fit_cover(grid_lens, params)
        in_cube = cover.contains(grid_lens)
        lap("cover")
        clusters = cluster_cover(grid_lab, in_cube, eps, params.min_samples, progress)
        lap("dbscan")
        nodes = make_nodes(clusters, grid.shape[0], params.redundant)
        n_c = len(nodes.members)
        if n_c == 0:
            raise ConfigError(f"colornet: no colour region found (eps={eps:.4g}, min_samples={params.min_samples});"
                              " increase eps or lower min_samples")
        e_nerve = nerve_edges(nodes.members, grid.shape[0])
        e_cyc = cyclic_edges(nodes, grid_lab, cover, eps, e_nerve) if params.cyclic_edges \
            else np.zeros((0, 2), dtype=np.intp)
        edges = np.concatenate([e_nerve, e_cyc]).astype(np.intp)
        kind = np.concatenate([np.zeros(len(e_nerve), np.uint8), np.ones(len(e_cyc), np.uint8)])
        order = np.lexsort((edges[:, 1], edges[:, 0])) if len(edges) else np.zeros(0, dtype=np.intp)
        edges, kind = edges[order].reshape(-1, 2), kind[order]
        mean_lab = np.stack([grid_lab[m].mean(axis=0) for m in nodes.members])
        weights = hyab(mean_lab[edges[:, 0]], mean_lab[edges[:, 1]]) if len(edges) else np.zeros(0)
        delta = similarity_matrix(n_c, edges, weights)
        lap("nerve_delta")
        log.info("colornet: %d regions, %d edges (%d cyclic); building the 256^3 membership", n_c, len(edges),
                 len(e_cyc))
        model = MembershipModel(params, cover, clusters, nodes, grid_lab, eps, workers=workers)
        lut, set_table, set_counts = build_lut(model, grid, nodes, progress=progress)
        lap("membership")
        sizes = np.array([m.size for m in nodes.members], dtype=np.int64)
        arrays = {
            "eps": np.array(eps, dtype=np.float64),
            "cover_centers": cover.centers, "cover_radius": cover.radius, "cover_bounds": cover.bounds,
            "node_ptr": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
            "node_members": np.concatenate(nodes.members).astype(np.int32),
            "node_cubes": nodes.cubes,
            "mean_lab": mean_lab, "mean_rgb": lab_to_srgb_uint8(mean_lab),
            "edges": edges.astype(np.int32), "edge_kind": kind, "edge_weight": weights.astype(np.float64),
            "delta": delta, "lut": lut, "set_table": set_table,
        }
        seconds = time.perf_counter() - t0
        meta = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "algorithm_version": ALGORITHM_VERSION,
            "key": params_key(params), "params": params_to_dict(params), "eps": eps,
            "grid_max_nn_hyab": spacing, "n_regions": n_c, "n_edges": int(len(edges)),
            "n_cyclic_edges": int(kind.sum()), "n_raw_clusters": int(nodes.raw_to_node.size),
            "n_sets": int(set_table.shape[0]), "set_counts": [int(x) for x in set_counts],
            "n_grid": int(grid.shape[0]),
            "n_grid_clustered": int(np.unique(np.concatenate(nodes.members)).size),
            "build_seconds": seconds, "build_timings": timings,
        }
        net = cls(params, arrays, meta)
        meta["coverage"] = net.coverage
        log.info("colornet: coverage %.4f%% of 256^3, %d membership sets, %.1f s", 100 * net.coverage,
                 set_table.shape[0], seconds)
        return net

    # ---- persistence -----------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write ``network.npz`` + ``meta.json`` so that ``path`` names a complete folder of them; returns ``path``.

        The files go into a new hidden version folder beside ``path`` (``.<name>.<random>.v``) and ``path``
        becomes a relative symbolic link to it, swapped in with one ``rename(2)`` over the old link: a reader
        (:meth:`load`, another process) always finds a complete network at ``path``, the old one or the new one,
        never no folder. The replaced version folder is then removed (a reader that resolved the old link a
        moment before retries, see :meth:`load`). A ``path`` that is a real folder (written before this layout)
        is moved into a version folder first (the one step at which it is briefly absent; :meth:`load` waits for
        the link then). A full disk raises :class:`~thor2exp.errors.DiskFullError` naming ``path`` and leaves no
        temporary folder.
        """
        path = Path(path)
        with disk_full_as_error(path):
            path.parent.mkdir(parents=True, exist_ok=True)
            _remove_stale_versions(path)
            tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
            version = tmp.with_name(tmp.name[:-len(".tmp")] + VERSION_SUFFIX)
            link = tmp.with_name(tmp.name[:-len(".tmp")] + ".lnk")
            legacy = None
            try:
                np.savez_compressed(tmp / "network.npz", **self._a)
                meta = dict(self._meta, complete=True)
                atomic_write_text(tmp / "meta.json", json.dumps(meta, indent=1, sort_keys=True))
                os.chmod(tmp, 0o755)  # mkdtemp's 0700 would hide a shared cache from the group
                os.replace(tmp, version)
                os.symlink(version.name, link)
                old = _link_target(path)
                if path.is_dir() and not path.is_symlink():  # the older layout: a real folder
                    legacy = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=VERSION_SUFFIX))
                    os.replace(path, legacy / "x")
                    old = legacy
                os.replace(link, path)  # atomic: readers see the old network or the new one
            except BaseException:
                if link.is_symlink():
                    link.unlink()
                if legacy is not None and (legacy / "x").is_dir() and not os.path.lexists(path):
                    os.replace(legacy / "x", path)  # put the older folder back
                if legacy is not None:
                    shutil.rmtree(legacy, ignore_errors=True)
                if _link_target(path) != version:
                    shutil.rmtree(version, ignore_errors=True)
                shutil.rmtree(tmp, ignore_errors=True)
                raise
            if old is not None and old != version and old.parent == path.parent \
                    and old.name.startswith(f".{path.name}.") and old.name.endswith(VERSION_SUFFIX):
                shutil.rmtree(old, ignore_errors=True)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ColorNetwork":
        """Load a folder written by :meth:`save`. Raises :class:`DatasetError` naming the file when it is
        missing, incomplete, corrupt or of another format version (rebuild it with ``get_or_build``).

        ``path`` is resolved once per attempt (both files are read from the same version folder); if a
        concurrent :meth:`save` removed that version between the resolution and the reads, the link is read
        again (a few attempts), so a reader never fails because of a concurrent save."""
        path = Path(path)
        for attempt in range(LOAD_ATTEMPTS):
            folder = path.parent / os.readlink(path) if path.is_symlink() else path
            try:
                return cls._load_folder(folder, shown=path)
            except DatasetError:
                if attempt + 1 < LOAD_ATTEMPTS and _save_in_progress(path, folder):
                    time.sleep(0.05 * (attempt + 1))
                    continue
                raise
        raise AssertionError("unreachable")  # pragma: no cover

    @classmethod
    def _load_folder(cls, folder: Path, shown: Path) -> "ColorNetwork":
        meta_path, npz_path = shown / "meta.json", shown / "network.npz"
        for p, real in ((meta_path, folder / "meta.json"), (npz_path, folder / "network.npz")):
            if not real.is_file():
                raise DatasetError(p, "missing; expected a colour network folder written by ColorNetwork.save")
        try:
            meta = json.loads((folder / "meta.json").read_text())
        except (OSError, ValueError) as e:
            raise DatasetError(meta_path, f"unreadable JSON ({e}); {REBUILD_HINT}") from e
        if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION \
                or not meta.get("complete"):
            raise DatasetError(meta_path, f"not a complete {FORMAT} v{FORMAT_VERSION} artifact; "
                                          f"{REBUILD_HINT}")
        try:
            params = _params_from_dict(meta["params"])
        except (KeyError, TypeError, ConfigError) as e:
            raise DatasetError(meta_path, f"bad 'params' ({e}); {REBUILD_HINT}") from e
        try:
            with np.load(folder / "network.npz", allow_pickle=False) as z:
                arrays = {k: z[k] for k in _ARRAYS}
        except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise DatasetError(npz_path, f"corrupt or incomplete ({e}); {REBUILD_HINT}") from e
        if arrays["lut"].shape != (N_SRGB,) or arrays["set_table"].shape[1] != arrays["delta"].shape[0]:
            raise DatasetError(npz_path, f"inconsistent array shapes; {REBUILD_HINT}")
        return cls(params, arrays, meta)

    # ---- properties ------------------------------------------------------------------------------------------
    @property
    def params(self) -> ColorNetworkParams:
        return self._params

    @property
    def key(self) -> str:
        return params_key(self._params)

    @property
    def meta(self) -> dict[str, Any]:
        """Summary metadata (counts, eps, coverage, build seconds) as written to ``meta.json``."""
        return dict(self._meta)

    @property
    def eps(self) -> float:
        return float(self._a["eps"])

    @property
    def n_regions(self) -> int:
        return int(self._a["delta"].shape[0])

    @property
    def delta(self) -> np.ndarray:
        return self._a["delta"]

    @property
    def mean_lab(self) -> np.ndarray:
        return self._a["mean_lab"]

    @property
    def mean_rgb(self) -> np.ndarray:
        return self._a["mean_rgb"]

    @property
    def edges(self) -> np.ndarray:
        return self._a["edges"].astype(np.intp)

    @property
    def edge_kind(self) -> np.ndarray:
        return self._a["edge_kind"]

    @property
    def edge_weight(self) -> np.ndarray:
        return self._a["edge_weight"]

    @property
    def node_cubes(self) -> np.ndarray:
        return self._a["node_cubes"]

    @property
    def cover(self) -> Cover:
        return Cover(centers=self._a["cover_centers"], radius=self._a["cover_radius"],
                     bounds=self._a["cover_bounds"], grid_shape=tuple(int(n) for n in self._params.n_cubes))

    @property
    def grid_rgb(self) -> np.ndarray:
        return srgb_grid(self._params.grid_levels)

    def members(self, node: int) -> np.ndarray:
        """Grid indices (into :attr:`grid_rgb`) of the colours of node ``node``."""
        ptr = self._a["node_ptr"]
        return self._a["node_members"][ptr[node]:ptr[node + 1]].astype(np.intp)

    @property
    def lut(self) -> np.ndarray:
        return self._a["lut"]

    @property
    def set_table(self) -> np.ndarray:
        return self._a["set_table"]

    @property
    def set_phi(self) -> np.ndarray:
        return self._set_phi

    @property
    def coverage(self) -> float:
        return self._coverage

    # ---- queries ---------------------------------------------------------------------------------------------
    def set_ids(self, rgb: np.ndarray) -> np.ndarray:
        """(N, 3) uint8 sRGB -> (N,) uint16 membership-set ids (0 = in no region). ``phi == set_phi[set_ids]``."""
        return np.take(self._a["lut"], rgb_index(rgb))

    def membership(self, rgb: np.ndarray) -> np.ndarray:
        """(N, 3) uint8 sRGB -> (N, n_c) bool: 1[ω ∈ X^λ] of THOR2 eq. 4 (spec A8)."""
        return np.take(self._a["set_table"], self.set_ids(rgb), axis=0)  # take: ~3x faster than fancy indexing

    def phi(self, rgb: np.ndarray) -> np.ndarray:
        """(N, 3) uint8 sRGB -> (N, n_c) float64: each row spreads unit mass 1/count over the colour's regions
        (the per-point term of THOR2's φ); a zero row for a colour in no region (0/0 := 0, spec A8)."""
        return np.take(self._set_phi, self.set_ids(rgb), axis=0)

    def summary(self) -> dict[str, Any]:
        """Plain-JSON summary: key, regions, edges, coverage, eps, sets, build seconds."""
        m = self._meta
        return {"key": self.key, "n_regions": self.n_regions, "n_edges": int(len(self._a["edges"])),
                "n_cyclic_edges": int(self._a["edge_kind"].sum()), "coverage": self.coverage, "eps": self.eps,
                "n_sets": int(self._a["set_table"].shape[0]), "n_raw_clusters": m.get("n_raw_clusters"),
                "n_grid": m.get("n_grid"), "n_grid_clustered": m.get("n_grid_clustered"),
                "build_seconds": m.get("build_seconds"), "params": params_to_dict(self._params)}

    def __repr__(self) -> str:
        return (f"ColorNetwork(key={self.key}, n_regions={self.n_regions}, edges={len(self._a['edges'])}, "
                f"coverage={self.coverage:.4f})")


#: Suffix of the version folders that a saved network's link points to (``.<key>.<random>.v``).
VERSION_SUFFIX = ".v"
#: Attempts of :meth:`ColorNetwork.load` when a concurrent save replaced the version it was reading.
LOAD_ATTEMPTS = 5
#: A version or temporary folder of a network that is not linked is removed by the next save after this long
#: (a finished version is linked within milliseconds; a temporary folder lives for one build's save).
STALE_VERSION_S = 3600.0


def _link_target(path: Path) -> Path | None:
    """The folder the link ``path`` points to (None when ``path`` is not a link)."""
    try:
        return path.parent / os.readlink(path)
    except OSError:
        return None


def _save_in_progress(path: Path, folder: Path) -> bool:
    """Whether a failed read of ``folder`` may be a concurrent save's doing: the link moved on, the version read
    was removed, or a folder of the older layout is briefly absent while being replaced."""
    if path.is_symlink():
        return _link_target(path) != folder or not folder.exists()
    return not path.exists() and any(path.parent.glob(f".{path.name}.*{VERSION_SUFFIX}"))


def _remove_stale_versions(path: Path, now: float | None = None) -> None:
    """Remove version and temporary folders of ``path`` that are not linked and older than STALE_VERSION_S (left
    by an interrupted or concurrent save)."""
    now = time.time() if now is None else now
    current = _link_target(path)
    for p in path.parent.glob(f".{path.name}.*"):
        if p == current or not (p.name.endswith(VERSION_SUFFIX) or p.name.endswith(".tmp")):
            continue
        try:
            if now - p.lstat().st_mtime > STALE_VERSION_S:
                shutil.rmtree(p, ignore_errors=True)
        except OSError:
            continue


#: What :meth:`ColorNetwork.load` suggests for a broken artifact (``get_or_build`` rebuilds it without asking).
REBUILD_HINT = "delete the folder to rebuild it (thor2-colornet or get_or_build rebuilds a missing one)"


def _params_from_dict(d: dict[str, Any]) -> ColorNetworkParams:
    from ..config import build_params

    return build_params(ColorNetworkParams, d, "colornet")


def get_or_build(params: ColorNetworkParams | None = None, cache_dir: str | os.PathLike | None = None,
                 progress: Progress | None = None, workers: int = 1) -> ColorNetwork:
    """Load ``<cache_dir>/<key>/`` if complete, else build and save it there (``cache_dir`` defaults to
    :func:`default_cache_dir`). A corrupt or mismatching entry is rebuilt with a warning."""
    params = params or ColorNetworkParams()
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = params_key(params)
    path = cache_dir / key
    if path.exists():
        try:
            net = ColorNetwork.load(path)
            if net.key == key and net.params == params:
                return net
            warnings.warn(f"{path}: cached colour network has key {net.key}, expected {key}; rebuilding it")
        except DatasetError as e:  # get_or_build rebuilds it itself: the load hint would contradict that
            warnings.warn(f"{e.path}: {e.problem.replace('; ' + REBUILD_HINT, '')}; rebuilding it")
    net = ColorNetwork.build(params, progress=progress, workers=workers)
    if path.exists():  # another process finished the same network meanwhile: keep its copy (same content)
        try:
            other = ColorNetwork.load(path)
            if other.key == key and other.params == params:
                return net
        except DatasetError:
            pass
    try:
        net.save(path)
    except OSError:
        # another process may have finished the same entry in the meantime: fine if it is complete
        if not (path / "meta.json").is_file():
            raise
    return net


# ColorNetworkParams / params_key / default_cache_dir / Progress are defined in .params and re-exported here.
__all__ = ["ColorNetwork", "ColorNetworkParams", "Progress", "default_cache_dir", "get_or_build", "params_key"]
