"""Input validation, in numpy and before tracing: images, intrinsics, the prior, per-sample values.

Every check raises ``ValueError`` naming the argument (and the sample) at fault, so a malformed
input never reaches the jitted core (where it would trace a new shape or fail inside XLA).
"""

from __future__ import annotations

import numpy as np

from hiacc_jax.config import LMConfig, ModelConfig
from hiacc_jax.pose import Pose, PoseScale


def check_images(name: str, x, *, square: bool) -> np.ndarray:
    """(B, H, W, 3) RGB, float in [0, 1] or uint8 (divided by 255), finite -> float32."""
    x = np.asarray(x)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (B, H, W, 3) (RGB, channels last), got {x.shape}")
    if square and x.shape[1] != x.shape[2]:
        raise ValueError(f"{name} must be square tiles (B, A, A, 3), got {x.shape}")
    if min(x.shape[1:3]) < 16:
        raise ValueError(f"{name}: images of {x.shape[1]}x{x.shape[2]} are too small (min 16 px)")
    if x.dtype == np.uint8:
        return x.astype(np.float32) / np.float32(255.0)
    if not np.issubdtype(x.dtype, np.floating):
        raise ValueError(f"{name} must be float in [0, 1] or uint8, got dtype {x.dtype}")
    x = x.astype(np.float32)
    finite = np.isfinite(x).reshape(x.shape[0], -1).all(axis=1)
    if not finite.all():
        raise ValueError(f"{name}: sample {int(np.argmin(finite))} contains NaN or inf")
    lo, hi = float(x.min()), float(x.max())
    if lo < -1e-6 or hi > 1.0 + 1e-6:
        raise ValueError(
            f"{name} values must lie in [0, 1] (float RGB, k/255), got range [{lo:.4g}, {hi:.4g}]"
            + ("; 0..255 images: pass uint8 or divide by 255" if hi > 1.5 else "")
        )
    return x


def check_intrinsics(K, B: int, grd_hw) -> np.ndarray:
    """(B, 3, 3) float32 plausible pinhole intrinsics of (H, W) images; (3, 3) is broadcast."""
    K = np.asarray(K, np.float64)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (B, 3, 3))
    if K.shape != (B, 3, 3):
        raise ValueError(f"K must have shape ({B}, 3, 3) (or (3, 3) for all), got {K.shape}")
    H, W = grd_hw
    for b in range(B):
        k = K[b]
        where = f"K[{b}] = {k.tolist()}"
        if not np.all(np.isfinite(k)):
            raise ValueError(f"{where}: not finite")
        if not np.allclose(k[2], [0, 0, 1]) or abs(k[1, 0]) > 1e-9:
            raise ValueError(f"{where}: an intrinsic matrix has rows (fx s cx), (0 fy cy), (0 0 1)")
        fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
        if not (0.05 * W <= fx <= 20 * W and 0.05 * H <= fy <= 20 * W and 0.2 <= fy / fx <= 5):
            raise ValueError(
                f"{where}: implausible focal lengths fx={fx:.4g}, fy={fy:.4g} for a {H}x{W} image "
                "(is K scaled to the image size given?)"
            )
        if not (-0.5 <= cx <= W - 0.5):
            raise ValueError(f"{where}: principal point cx={cx:.4g} outside the image width {W}")
        if not (-0.5 <= cy < H - 1):
            raise ValueError(
                f"{where}: principal point cy={cy:.4g} leaves no ground rows below the horizon "
                f"in a {H}-row image"
            )
    return K.astype(np.float32)


def per_sample(name: str, value, B: int) -> np.ndarray:
    """A finite scalar or (B,) value -> (B,) float64."""
    v = np.asarray(value, np.float64)
    if v.ndim == 0:
        v = np.full((B,), float(v))
    if v.shape != (B,):
        raise ValueError(f"{name} must be a scalar or shape ({B},), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(
            f"{name}: sample {int(np.argmin(np.isfinite(v)))} is not finite ({v.tolist()})"
        )
    return v


def resolve_prior(prior=None, prior_lon_m=None, prior_lat_m=None, prior_heading_deg=None):
    """The prior as ``(Pose, names)`` from either a :class:`~hiacc_jax.pose.Pose` or the keyword
    fields (not both; a missing field is 0); ``names`` label the fields in error messages."""
    keywords = (prior_lon_m, prior_lat_m, prior_heading_deg)
    if prior is not None:
        if any(k is not None for k in keywords):
            raise ValueError(
                "give the prior either as a Pose or as prior_lon_m/prior_lat_m/prior_heading_deg, "
                "not both"
            )
        if not isinstance(prior, Pose):
            raise ValueError(
                f"prior must be a hiacc_jax.pose.Pose (named fields), got {type(prior).__name__}; "
                "for a (..., 3) (lon, lat, heading) array use Pose.from_array"
            )
        return prior, ("prior.lon_m", "prior.lat_m", "prior.heading_deg")
    pose = Pose(*(0.0 if k is None else k for k in keywords))
    return pose, ("prior_lon_m", "prior_lat_m", "prior_heading_deg")


def check_prior(prior: Pose, B: int, cfg: LMConfig, names=None) -> np.ndarray:
    """Normalised (B, 3) initial pose ξ (POSE_ORDER) from a metric prior whose fields are scalars
    or (B,), each inside its search range (a zero range needs a zero prior)."""
    names = tuple(f"prior.{f}" for f in Pose._fields) if names is None else names
    scale = PoseScale.of(cfg)
    fields = []
    for name, value, rng in zip(names, prior, scale, strict=True):
        v = per_sample(name, value, B)
        bad = np.flatnonzero(np.abs(v) > rng * (1 + 1e-6))
        if bad.size:
            raise ValueError(
                f"{name}[{int(bad[0])}] = {v[bad[0]]:.6g} is outside the search range ±{rng:g}"
                + (" (this DoF is fixed by a zero range)" if rng == 0 else "")
            )
        fields.append(v)
    return Pose(*fields).to_normalized(scale).astype(np.float32)


def prepare_inputs(
    config: ModelConfig,
    sat,
    grd,
    K,
    prior: Pose | None = None,
    *,
    prior_lon_m=None,
    prior_lat_m=None,
    prior_heading_deg=None,
    sat_extent_m=None,
    feature_mode: str = "unet",
):
    """Validate and convert the inputs of :func:`~hiacc_jax.inference.localize` (numpy).

    Returns the core's arrays ``(sat, grd, K, init_pose_norm, sat_extent_m)``: (B, A, A, 3),
    (B, H, W, 3) float32 in [0, 1], (B, 3, 3), (B, 3) ξ in POSE_ORDER, (B,) metres. Raises
    ValueError naming the bad argument."""
    sat = check_images("sat", sat, square=True)
    grd = check_images("grd", grd, square=False)
    B = sat.shape[0]
    if grd.shape[0] != B:
        raise ValueError(f"sat and grd batch sizes differ: {B} vs {grd.shape[0]}")
    if feature_mode == "rgb":
        for name, x in (("sat", sat), ("grd", grd)):
            if x.shape[1] % 8 or x.shape[2] % 8:
                raise ValueError(
                    f"{name}: rgb features need sizes divisible by 8, got {x.shape[1:3]}"
                )
    K = check_intrinsics(K, B, grd.shape[1:3])
    prior, names = resolve_prior(prior, prior_lon_m, prior_lat_m, prior_heading_deg)
    init = check_prior(prior, B, config.lm, names)
    ext = per_sample(
        "sat_extent_m", config.sat_extent_m if sat_extent_m is None else sat_extent_m, B
    )
    if np.any(ext <= 0):
        raise ValueError(f"sat_extent_m must be > 0 metres, got {ext.tolist()}")
    return sat, grd, K, init, ext.astype(np.float32)
