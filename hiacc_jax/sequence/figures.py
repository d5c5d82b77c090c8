"""The figure of one fused drive: the fused track with its 95 % ellipses, the single-frame
estimates, the priors and the truth over the drive's satellite tiles (matplotlib, Agg)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def plot_drive(d, path: Path, mpp: float) -> Path:
    """Write the figure of ``d`` (a :class:`hiacc_jax.sequence.drive.DriveResult`) to ``path``
    (PNG); ``mpp``: the tiles' metres per pixel. Returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hiacc_jax.data.kitti_layout import read_png_rgb

    fig, ax = plt.subplots(figsize=(7, 7))
    drawn: list[np.ndarray] = []
    for i, p in enumerate(d.sat_paths):  # tiles along the drive, a new one every ~40 m
        if drawn and min(np.linalg.norm(d.gps_en[i] - q) for q in drawn) < 40.0:
            continue
        img = read_png_rgb(p, "satellite tile")
        h = img.shape[0] / 2 * mpp
        e0, n0 = d.gps_en[i]
        ax.imshow(img, extent=(e0 - h, e0 + h, n0 - h, n0 + h), origin="upper", zorder=0)
        drawn.append(d.gps_en[i])
    ax.plot(d.truth[:, 0], d.truth[:, 1], "-", color="lime", lw=2, label="ground truth", zorder=2)
    ax.plot(d.prior[:, 0], d.prior[:, 1], ".", color="white", ms=4, label="prior", zorder=2)
    ok = d.usable
    ax.plot(d.z[ok, 0], d.z[ok, 1], "x", color="red", ms=6, label="single frame", zorder=3)
    ax.plot(
        d.fused[:, 0],
        d.fused[:, 1],
        "-o",
        color="deepskyblue",
        ms=3,
        lw=1.5,
        label="fused (Kalman)",
        zorder=4,
    )
    t = np.linspace(0, 2 * np.pi, 60)
    circle = np.stack([np.cos(t), np.sin(t)])
    r95 = math.sqrt(5.991464547107979)
    for x, P in zip(d.fused, d.fused_P, strict=True):  # 95 % position ellipses
        w, V = np.linalg.eigh(P[:2, :2])
        e = V @ (np.sqrt(np.maximum(w, 0))[:, None] * circle) * r95
        ax.plot(x[0] + e[0], x[1] + e[1], "-", color="deepskyblue", lw=0.5, alpha=0.6, zorder=4)
    pts = np.concatenate([d.truth[:, :2], d.fused[:, :2], d.prior[:, :2]])
    c, half = pts.mean(0), max(np.ptp(pts, 0).max() / 2 + 10, 20)
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[1] - half, c[1] + half)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{d.drive}: fused vs single-frame estimates")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
