"""Figures of a localization (matplotlib, Agg backend; no window is ever opened).

:func:`plot_localization` draws, for a few samples, the paper's Fig. 5: the aligned satellite tile
with the poses (the prior: circle, every LM iterate: dots on the path, the truth: star, the final
estimate: cross; each with a tick along its heading), a scale bar in metres, a zoomed inset around
the truth and the sample's errors (lateral/longitudinal m, heading deg) in the title; beside it
the real ground image over the satellite image warped into the ground view at the final pose (the
flat-ground homography of :func:`hiacc_jax.projection.project_sat_to_grd`). A well-localized
sample shows the road markings and kerbs of the warped view where the real image has them.
:func:`plot_error_cdf` draws a whole split's error distributions (lateral, longitudinal, heading),
the zero-motion prior against the model.

Poses are normalised ``(ŝu, ŝv, θ̂)`` (spec §2.4); the markers use
:meth:`hiacc_jax.pose.Pose.camera_px` and :func:`hiacc_jax.geometry.camera_forward_px`
(satellite pixels, ``u`` right, ``v`` down, heading counter-clockwise as displayed).
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")  # before pyplot: figures are files, never windows

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hiacc_jax import geometry  # noqa: E402
from hiacc_jax.config import ModelConfig  # noqa: E402
from hiacc_jax.eval import metrics  # noqa: E402
from hiacc_jax.pose import Pose, PoseScale  # noqa: E402
from hiacc_jax.projection import project_sat_to_grd  # noqa: E402

#: Marker colour, shape and size (points) of the prior, the iterates, the truth and the final
#: estimate: distinct shapes, so that no marker reads as a car of the satellite image.
MARKERS = {
    "init": ("#1f77b4", "o", 9),
    "iterate": ("#ffbf00", ".", 6),
    "truth": ("#00e000", "*", 15),
    "final": ("#ff00ff", "X", 10),
}
#: Length of the heading tick drawn from each marker (metres).
HEADING_TICK_M = 4.0


@dataclass
class LocalizationSample:
    """One sample to draw.

    sat (A, A, 3) float [0, 1]: the aligned satellite tile the model saw; grd (H, W, 3) float
    [0, 1] with intrinsics K (3, 3); gt_pose, init_pose (3,) and poses (S, 3) normalised
    (ŝu, ŝv, θ̂), ``poses[-1]`` the final estimate; name: a label (the split-list path).
    """

    sat: np.ndarray
    grd: np.ndarray
    K: np.ndarray
    gt_pose: np.ndarray
    init_pose: np.ndarray
    poses: np.ndarray
    name: str = ""


def metric_pose(pose_norm, model_config: ModelConfig) -> np.ndarray:
    """Normalised (..., 3) -> (..., 3) = (lon m, lat m, heading rad), the geometry's form."""
    pose = Pose.from_normalized(np.asarray(pose_norm, np.float32), PoseScale.of(model_config.lm))
    return np.asarray(pose.as_geometry())


def pose_arrows_px(poses_norm, sat_side_px: int, model_config: ModelConfig):
    """Arrow tails (N, 2) and unit directions (N, 2) in satellite pixels (u, v) for poses (N, 3)."""
    mpp = model_config.sat_extent_m / sat_side_px
    origin = geometry.satellite_origin_px(sat_side_px, model_config.lm.satellite_origin)
    pose = Pose.from_normalized(
        np.atleast_2d(np.asarray(poses_norm, np.float32)), PoseScale.of(model_config.lm)
    )
    tails = np.asarray(pose.camera_px(mpp, origin))
    dirs = np.asarray(geometry.camera_forward_px(pose.heading_rad))
    return tails, dirs


def warp_satellite_to_ground(sample: LocalizationSample, pose_norm, model_config: ModelConfig):
    """The satellite tile seen from ``pose_norm`` in the ground camera: (H, W, 3), valid (H, W)."""
    side = sample.sat.shape[0]
    pose = Pose.from_normalized(np.asarray(pose_norm, np.float32), PoseScale.of(model_config.lm))
    values, valid = project_sat_to_grd(
        np.asarray(sample.sat, np.float32),
        np.asarray(sample.K, np.float32),
        tuple(sample.grd.shape[:2]),
        np.asarray(pose.as_array(), np.float32),
        meters_per_pixel=model_config.sat_extent_m / side,
        camera_height_m=model_config.lm.camera_height_m,
        origin=model_config.lm.satellite_origin,
    )
    return np.asarray(values), np.asarray(valid)


def sample_errors(sample: LocalizationSample, model_config: ModelConfig) -> dict[str, float]:
    """The final estimate's and the prior's errors of one sample: ``lateral_m``,
    ``longitudinal_m``, ``angle_deg`` and ``init_...`` (:func:`hiacc_jax.eval.metrics.
    per_sample_errors`, the tables' definitions)."""
    final = np.asarray(sample.poses, np.float64).reshape(-1, 3)[-1:]
    errs = metrics.per_sample_errors(
        final, np.asarray(sample.gt_pose, np.float64)[None], PoseScale.of(model_config.lm)
    )
    return {k: float(v[0]) for k, v in errs.items()}


def _scale_bar_m(extent_m: float) -> float:
    """A round length (m) of about a fifth of ``extent_m``."""
    for length in (1, 2, 5, 10, 20, 25, 50, 100, 200, 500):
        if length >= extent_m / 5:
            return float(length)
    return float(round(extent_m / 5))


def _draw_scale_bar(ax, mpp: float, extent_m: float) -> None:
    from matplotlib.offsetbox import AnchoredOffsetbox, AuxTransformBox, TextArea, VPacker
    from matplotlib.patches import Rectangle

    length_m = _scale_bar_m(extent_m)
    box = AuxTransformBox(ax.transData)
    box.add_artist(Rectangle((0, 0), length_m / mpp, 0, ec="white", lw=3))
    label = TextArea(f"{length_m:g} m", textprops=dict(color="white", fontsize=8))
    packed = VPacker(children=[box, label], align="center", pad=0, sep=3)
    bar = AnchoredOffsetbox(loc="lower left", child=packed, pad=0.4, frameon=True, borderpad=0.4)
    bar.patch.set(facecolor="black", alpha=0.5, edgecolor="none")
    ax.add_artist(bar)


def _draw_poses(ax, s: LocalizationSample, model_config: ModelConfig, tick_px: float, legend):
    poses = np.asarray(s.poses, np.float64).reshape(-1, 3)
    side = s.sat.shape[0]
    path_px, _ = pose_arrows_px(
        np.concatenate([np.asarray(s.init_pose)[None], poses]), side, model_config
    )
    color = MARKERS["iterate"][0]
    ax.plot(path_px[:, 0], path_px[:, 1], "-", color=color, lw=0.8, alpha=0.8)
    for key, group in (
        ("iterate", poses[:-1]),
        ("init", np.asarray(s.init_pose)[None]),
        ("truth", np.asarray(s.gt_pose)[None]),
        ("final", poses[-1:]),
    ):
        if len(group) == 0:
            continue
        color, marker, size = MARKERS[key]
        tails, dirs = pose_arrows_px(group, side, model_config)
        heads = tails + dirs * tick_px
        for (u0, v0), (u1, v1) in zip(tails, heads, strict=True):
            ax.plot([u0, u1], [v0, v1], "-", color=color, lw=1.2)
        ax.plot(
            tails[:, 0],
            tails[:, 1],
            linestyle="none",
            marker=marker,
            markersize=size,
            markerfacecolor=color,
            markeredgecolor="black",
            markeredgewidth=0.6,
            label=key if legend else None,
        )


def localization_figure(
    samples: list[LocalizationSample], model_config: ModelConfig, title: str = ""
):
    """The figure of :func:`plot_localization` (a matplotlib Figure; close it when done)."""
    if not samples:
        raise ValueError("plot_localization needs at least one sample")
    n = len(samples)
    fig, axes = plt.subplots(
        n, 2, figsize=(11, 5.2 * n), squeeze=False, gridspec_kw={"width_ratios": [1, 1.6]}
    )
    for row, s in enumerate(samples):
        if s.sat.ndim != 3 or s.sat.shape[0] != s.sat.shape[1]:
            raise ValueError(
                f"sample {s.name!r}: satellite image must be (A, A, 3), got {s.sat.shape}"
            )
        poses = np.asarray(s.poses, np.float64).reshape(-1, 3)
        side = s.sat.shape[0]
        mpp = model_config.sat_extent_m / side
        tick_px = HEADING_TICK_M / mpp
        err = sample_errors(s, model_config)
        ax = axes[row, 0]
        ax.imshow(np.clip(s.sat, 0, 1))
        _draw_poses(ax, s, model_config, tick_px, legend=True)
        ax.set_xlim(0, side - 1)
        ax.set_ylim(side - 1, 0)
        ax.set_title(
            f"{s.name}\nerror: lateral {err['lateral_m']:.2f} m, longitudinal "
            f"{err['longitudinal_m']:.2f} m, heading {err['angle_deg']:.2f}°\n(prior: "
            f"{err['init_lateral_m']:.2f} m, {err['init_longitudinal_m']:.2f} m, "
            f"{err['init_angle_deg']:.2f}°)",
            fontsize=7,
        )
        ax.legend(loc="lower right", fontsize=7, framealpha=0.7)
        ax.set_xticks([])
        ax.set_yticks([])
        _draw_scale_bar(ax, mpp, model_config.sat_extent_m)

        # The zoom around the truth: wide enough for the final estimate when it is near.
        tu, tv = pose_arrows_px(np.asarray(s.gt_pose)[None], side, model_config)[0][0]
        fu, fv = pose_arrows_px(poses[-1:], side, model_config)[0][0]
        tu, tv = float(tu), float(tv)
        miss_px = float(np.hypot(fu - tu, fv - tv))
        half = float(np.clip(1.3 * miss_px, 5.0 / mpp, side / 6))
        inset = ax.inset_axes([0.60, 0.60, 0.39, 0.39])
        inset.imshow(np.clip(s.sat, 0, 1))
        _draw_poses(inset, s, model_config, tick_px * 0.5, legend=False)
        inset.set_xlim(tu - half, tu + half)
        inset.set_ylim(tv + half, tv - half)
        inset.set_xticks([])
        inset.set_yticks([])
        inset.text(
            0.03,
            0.04,
            f"zoom: {2 * half * mpp:.0f} m across",
            transform=inset.transAxes,
            fontsize=6,
            color="white",
            bbox=dict(facecolor="black", alpha=0.5, edgecolor="none", pad=1),
        )
        ax.indicate_inset_zoom(inset, edgecolor="white")

        warped, valid = warp_satellite_to_ground(s, poses[-1], model_config)
        grd = np.clip(np.asarray(s.grd, np.float32), 0, 1)
        shown = np.where(valid[..., None], np.clip(warped, 0, 1), 0.5)
        gap = np.ones((max(grd.shape[0] // 20, 2), grd.shape[1], 3), np.float32)
        ax = axes[row, 1]
        ax.imshow(np.concatenate([grd, gap, shown], axis=0))
        ax.set_title("ground image (top) / satellite warped at the final pose (bottom)", fontsize=8)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def _png(fig, dpi: int) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def plot_localization(
    samples: list[LocalizationSample], model_config: ModelConfig, title: str = "", dpi: int = 100
) -> bytes:
    """A PNG (bytes): one row per sample, [satellite with the poses | real ground over warped].

    The satellite panel shows the prior (circle), the LM iterates (dots on the path), the truth
    (star) and the final estimate (cross), each with a heading tick, a scale bar in metres, a
    zoomed inset around the truth, and the sample's errors (m, deg) in its title.
    Raises ValueError for an empty sample list or inconsistent shapes.
    """
    return _png(localization_figure(samples, model_config, title), dpi)


def error_cdf_figure(errors: dict, title: str = ""):
    """The figure of :func:`plot_error_cdf` (a matplotlib Figure; close it when done)."""
    panels = (
        ("lateral_m", "lateral error (m)"),
        ("longitudinal_m", "longitudinal error (m)"),
        ("angle_deg", "heading error (deg)"),
    )
    for key, _ in panels:
        for k in (key, f"init_{key}"):
            if k not in errors:
                raise KeyError(f"errors lack {k!r}; pass metrics.per_sample_errors' result")
    fig, axes = plt.subplots(1, len(panels), figsize=(12, 3.6), squeeze=False)
    for ax, (key, label) in zip(axes[0], panels, strict=True):
        for k, name, style in ((f"init_{key}", "prior (zero motion)", "--"), (key, "model", "-")):
            v = np.sort(np.abs(np.asarray(errors[k], np.float64)))
            frac = np.arange(1, len(v) + 1) / len(v)
            ax.step(
                v,
                frac * 100,
                where="post",
                linestyle=style,
                label=f"{name}, median {np.median(v):.2f}",
            )
        ax.set_xlabel(label)
        ax.set_ylabel("frames within (%)")
        ax.set_ylim(0, 100)
        ax.set_xlim(left=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    n = len(np.asarray(errors[panels[0][0]]))
    fig.suptitle(f"{title}: error distribution over {n} frames".strip(": "), fontsize=9)
    fig.tight_layout()
    return fig


def plot_error_cdf(errors: dict, title: str = "", dpi: int = 100) -> bytes:
    """A PNG (bytes): the cumulative distribution of the lateral, longitudinal and heading errors
    of a whole split, the zero-motion prior (dashed) against the model (solid). ``errors``:
    :func:`hiacc_jax.eval.metrics.per_sample_errors`' per-sample arrays (with ``init_``)."""
    return _png(error_cdf_figure(errors, title), dpi)
