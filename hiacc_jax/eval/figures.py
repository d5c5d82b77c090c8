"""Figures of a localization (matplotlib, Agg backend; no window is ever opened).

:func:`plot_localization` draws, for a few samples, the paper's Fig. 5: the aligned satellite tile
with the camera pose as arrows (initial = the prior, every LM iterate, the final and the true
pose), and beside it the real ground image over the satellite image warped into the ground view at
the final pose (the flat-ground homography of :func:`hiacc_jax.projection.project_sat_to_grd`).
A well-localized sample shows the road markings and kerbs of the warped view where the real image
has them.

Poses are normalised ``(ŝu, ŝv, θ̂)`` (spec §2.4); the arrows use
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
from hiacc_jax.pose import Pose, PoseScale  # noqa: E402
from hiacc_jax.projection import project_sat_to_grd  # noqa: E402

#: Arrow colours: prior, iterates, final, truth.
COLORS = {"init": "#1f77b4", "iterate": "#ffbf00", "final": "#d62728", "truth": "#2ca02c"}
ARROW_LENGTH_M = 6.0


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


def _draw_arrows(ax, tails, dirs, length_px, color, width, label, alpha=1.0):
    for k, ((u, v), (du, dv)) in enumerate(zip(tails, dirs, strict=True)):
        ax.arrow(
            u,
            v,
            du * length_px,
            dv * length_px,
            color=color,
            width=width,
            head_width=4 * width,
            length_includes_head=True,
            alpha=alpha,
            label=label if k == 0 else None,
        )


def plot_localization(
    samples: list[LocalizationSample], model_config: ModelConfig, title: str = "", dpi: int = 100
) -> bytes:
    """A PNG (bytes): one row per sample, [satellite + pose arrows | real ground over warped].

    Raises ValueError for an empty sample list or inconsistent shapes.
    """
    if not samples:
        raise ValueError("plot_localization needs at least one sample")
    n = len(samples)
    fig, axes = plt.subplots(
        n, 2, figsize=(11, 4.2 * n), squeeze=False, gridspec_kw={"width_ratios": [1, 1.6]}
    )
    for row, s in enumerate(samples):
        if s.sat.ndim != 3 or s.sat.shape[0] != s.sat.shape[1]:
            raise ValueError(
                f"sample {s.name!r}: satellite image must be (A, A, 3), got {s.sat.shape}"
            )
        poses = np.asarray(s.poses, np.float64).reshape(-1, 3)
        side = s.sat.shape[0]
        length_px = ARROW_LENGTH_M / (model_config.sat_extent_m / side)
        width = max(side / 400.0, 0.4)
        ax = axes[row, 0]
        ax.imshow(np.clip(s.sat, 0, 1))
        for key, group, alpha in (
            ("iterate", poses[:-1], 0.7),
            ("init", np.asarray(s.init_pose)[None], 1.0),
            ("truth", np.asarray(s.gt_pose)[None], 1.0),
            ("final", poses[-1:], 1.0),
        ):
            if len(group) == 0:
                continue
            tails, dirs = pose_arrows_px(group, side, model_config)
            _draw_arrows(
                ax,
                tails,
                dirs,
                length_px,
                COLORS[key],
                width * (0.6 if key == "iterate" else 1.0),
                key,
                alpha,
            )
        path_px, _ = pose_arrows_px(
            np.concatenate([np.asarray(s.init_pose)[None], poses]), side, model_config
        )
        ax.plot(path_px[:, 0], path_px[:, 1], "-", color=COLORS["iterate"], lw=0.8, alpha=0.7)
        ax.set_xlim(0, side - 1)
        ax.set_ylim(side - 1, 0)
        ax.set_title(s.name, fontsize=8)
        ax.legend(loc="lower right", fontsize=7)
        ax.axis("off")

        warped, valid = warp_satellite_to_ground(s, poses[-1], model_config)
        grd = np.clip(np.asarray(s.grd, np.float32), 0, 1)
        shown = np.where(valid[..., None], np.clip(warped, 0, 1), 0.5)
        gap = np.ones((max(grd.shape[0] // 20, 2), grd.shape[1], 3), np.float32)
        ax = axes[row, 1]
        ax.imshow(np.concatenate([grd, gap, shown], axis=0))
        ax.set_title("ground image (top) / satellite warped at the final pose (bottom)", fontsize=8)
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()
