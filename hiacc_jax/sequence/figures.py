"""The figure of one fused drive: the fused track with its 95 % ellipses, the single-frame
estimates, the priors and the truth over the drive's satellite tiles (matplotlib, Agg)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def _save(fig, path, dpi: int) -> Path:
    """Lay ``fig`` out, write it to ``path`` (PNG; folders made), close it; returns the path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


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
    return _save(fig, path, dpi=110)


def plot_track_errors(drive: str, t_s, errors: dict, sigma: dict, path, warmup: int = 10):
    """Error over time of one drive: lateral, longitudinal (m) and heading (deg) of every method
    in ``errors`` (``{name: Pose of (F,) fields}``, errors in the true camera's heading frame)
    and the closed-loop filter's 95 % band ``±1.96σ`` (``sigma``: ``{"lat_m", "lon_m",
    "heading_deg"}`` (F,)); the warm-up frames shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    t = np.asarray(t_s)
    for ax, field, unit in zip(
        axes, ("lat_m", "lon_m", "heading_deg"), ("m", "m", "deg"), strict=True
    ):
        band = 1.96 * np.asarray(sigma[field])
        ax.fill_between(t, -band, band, color="deepskyblue", alpha=0.25, label="closed loop 95 %")
        for name, err in errors.items():
            ax.plot(t, getattr(err, field), lw=1.0, label=name)
        ax.axhline(0, color="k", lw=0.5)
        if warmup and len(t) > warmup:
            ax.axvspan(t[0], t[warmup], color="0.85", zorder=0)
        ax.set_ylabel(f"{field.split('_')[0]} error ({unit})")
        allerr = np.concatenate([np.asarray(getattr(e, field)) for e in errors.values()])
        lim = float(np.nanpercentile(np.abs(allerr), 98))
        ax.set_ylim(-max(lim * 1.2, 0.5), max(lim * 1.2, 0.5))
    axes[0].legend(fontsize=7, loc="upper right", ncol=2)
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(f"{drive}: errors in the true camera frame (lateral positive left)")
    return _save(fig, path, dpi=100)


def plot_track_map(drive: str, map_rgb, extent_en, tracks: dict, path):
    """The tracks ``{name: (F, 3) world poses (E, N, ψ)}`` over a north-up map image ``map_rgb``
    (H, W, 3) covering ``extent_en`` = (E_min, E_max, N_min, N_max) metres."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    if map_rgb is not None:
        ax.imshow(map_rgb, extent=extent_en, origin="upper")
    styles = {"truth": ("k", 2.0), "dead reckoning": ("tab:red", 1.0)}
    for name, x in tracks.items():
        color, lw = styles.get(name, (None, 1.0))
        ax.plot(x[:, 0], x[:, 1], "-", color=color, lw=lw, label=name)
    ax.set_xlim(extent_en[0], extent_en[1])
    ax.set_ylim(extent_en[2], extent_en[3])
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{drive}: tracks over the map")
    ax.legend(fontsize=8, loc="upper right")
    return _save(fig, path, dpi=100)
