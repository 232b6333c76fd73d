"""Drawing of the colour network in the manner of THOR2's Fig. 2 (matplotlib, Agg backend, no display needed).

Two panels: the network in CIELAB (each region at its mean colour, L* up, painted with its mean sRGB colour,
marker area ~ number of grid colours; nerve edges solid, cyclic hue edges dashed), and the same graph in a
deterministic force-directed layout started from the (a*, b*) positions, which separates the greys that
share a* = b* = 0.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..runinfo import atomic_write_bytes
from .network import ColorNetwork


def spring_layout(n: int, edges: np.ndarray, init: np.ndarray, iterations: int = 300) -> np.ndarray:
    """Fruchterman-Reingold layout of a graph with ``n`` vertices, deterministic given ``init`` (n, 2).

    ``edges``: (n_e, 2) int. Returns (n, 2) float64 positions scaled to [-1, 1].
    """
    pos = np.array(init, dtype=np.float64)
    pos = pos - pos.mean(axis=0)
    pos /= max(np.abs(pos).max(), 1e-9)
    if n < 2:
        return pos
    k = 1.6 / np.sqrt(n)
    temp = 0.1
    for it in range(iterations):
        delta = pos[:, None, :] - pos[None, :, :]
        dist = np.maximum(np.linalg.norm(delta, axis=-1), 1e-3)
        force = (k * k / dist ** 2)[:, :, None] * delta  # repulsion between all pairs
        disp = force.sum(axis=1)
        if len(edges):
            d = pos[edges[:, 0]] - pos[edges[:, 1]]
            dn = np.maximum(np.linalg.norm(d, axis=1), 1e-3)
            f = (dn / k)[:, None] * d  # attraction along edges (dn² / k, along the unit vector)
            np.add.at(disp, edges[:, 0], -f)
            np.add.at(disp, edges[:, 1], f)
        length = np.maximum(np.linalg.norm(disp, axis=1), 1e-9)
        pos += disp / length[:, None] * np.minimum(length, temp)[:, None]
        temp = 0.1 * (1.0 - (it + 1) / iterations) + 1e-3
    pos -= pos.mean(axis=0)
    return pos / max(np.abs(pos).max(), 1e-9)


def draw_network(net: ColorNetwork, path: str | os.PathLike, title: str | None = None, dpi: int = 120) -> Path:
    """Draw ``net`` to a PNG at ``path`` (two panels, module docstring). Returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    lab = net.mean_lab
    rgb = net.mean_rgb / 255.0
    edges, kind = net.edges, net.edge_kind
    sizes = np.array([net.members(i).size for i in range(net.n_regions)], dtype=np.float64)
    area = 40.0 + 260.0 * np.sqrt(sizes / max(sizes.max(), 1.0))

    fig = plt.figure(figsize=(13, 6.2))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    for (u, v), kd in zip(edges, kind):
        ax3.plot([lab[u, 1], lab[v, 1]], [lab[u, 2], lab[v, 2]], [lab[u, 0], lab[v, 0]],
                 color="0.35", lw=0.8, ls="--" if kd else "-", zorder=1)
    ax3.scatter(lab[:, 1], lab[:, 2], lab[:, 0], s=area, c=rgb, edgecolors="k", linewidths=0.6, depthshade=False)
    ax3.set_xlabel("a*")
    ax3.set_ylabel("b*")
    ax3.set_zlabel("L*")
    ax3.set_title("regions at their mean colour (CIELAB)")
    ax3.view_init(elev=22, azim=-60)

    ax = fig.add_subplot(1, 2, 2)
    init = np.stack([lab[:, 1] + 0.4 * (lab[:, 0] - 50.0), lab[:, 2] + 0.6 * (lab[:, 0] - 50.0)], axis=1)
    pos = spring_layout(net.n_regions, edges, init)
    for (u, v), kd, w in zip(edges, kind, net.edge_weight):
        ax.plot(pos[[u, v], 0], pos[[u, v], 1], color="0.3", ls="--" if kd else "-",
                lw=0.6 + 2.4 / (1.0 + w / 10.0), zorder=1)
    ax.scatter(pos[:, 0], pos[:, 1], s=area * 1.6, c=rgb, edgecolors="k", linewidths=0.8, zorder=2)
    for i, (x, y) in enumerate(pos):
        ax.annotate(str(i), (x, y), ha="center", va="center", fontsize=7, zorder=3,
                    color="white" if lab[i, 0] < 55 else "black")
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title("colour network (force layout; edge width ~ 1/(1 + HyAB), dashed = cyclic)")
    fig.suptitle(title or f"Mapper colour network: {net.n_regions} regions, {len(edges)} edges "
                          f"({int(kind.sum())} cyclic), coverage {100 * net.coverage:.3f} %")
    fig.tight_layout()
    path = Path(path)
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())  # no torn PNG; a full disk raises DiskFullError naming it
    return path
