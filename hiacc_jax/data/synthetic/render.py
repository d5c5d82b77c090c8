"""Rendering of the synthetic town: ground views by column-wise ray marching, photometric pipelines.

Camera frame (spec §2.3): x right, y down, z forward; no pitch or roll, so the optical axis is
horizontal along the heading and every image column is one vertical plane through the camera.
World: E/N metres on the ground plane (height 0), heights up. Heading: radians, 0 = east,
counter-clockwise positive (the oxts yaw). Forward unit vector ``f = (cos h, sin h)``, right unit
vector ``r = (sin h, -cos h)`` in (E, N).

Ground view (the "voxel space" scheme): for each column, march depths z_k front to back; the solid
object at the column's ground point (height O) occupies rows from ``cy + fy (H_cam - O) / z_k``
down to the nearer ground/objects already drawn; floating tree canopies are drawn on top where
they are nearer than what is there. Pixels not covered by an object are exact ground-plane samples
(bilinear in the ground-albedo raster at the pixel's own ray/ground intersection), so with no
objects the view is an exact planar homography of the ground raster.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from hiacc_jax.data.satellite_tiles import bilinear_sample
from hiacc_jax.data.synthetic.noise import value_noise
from hiacc_jax.data.synthetic.town import (
    OBJ_BUILDING,
    OBJ_CAR,
    OBJ_KERB,
    OBJ_TRUNK,
    Town,
)

SKY = 0
GROUND = 1
OBJECT = 2
CANOPY = 3


def depth_steps(z_near: float = 0.3, z_far: float = 200.0) -> np.ndarray:
    """Marching depths (metres): 5 cm steps up to 5 m, then 1 % geometric growth."""
    near = np.arange(z_near, 5.0, 0.05)
    far = 5.0 * 1.01 ** np.arange(0, math.ceil(math.log(z_far / 5.0) / math.log(1.01)) + 1)
    return np.concatenate([near, far])


def _lookup_nearest(town: Town, e, n):
    r, c = town.en_to_rc(e, n)
    ri = np.rint(r).astype(np.intp)
    ci = np.rint(c).astype(np.intp)
    size = town.size_px
    ok = (ri >= 0) & (ri < size) & (ci >= 0) & (ci < size)
    return np.where(ok, ri, 0), np.where(ok, ci, 0), ok


def _expand_segments(top, bot, width):
    """Pixels of per-(step, column) row segments [top, bot): (flat segment index, row)."""
    n = np.clip(bot - top, 0, None)
    idx = np.flatnonzero(n > 0)
    counts = n.ravel()[idx]
    seg = np.repeat(idx, counts)
    start = np.repeat(np.cumsum(counts) - counts, counts)
    rows = top.ravel()[seg] + (np.arange(seg.size) - start)
    return seg, rows


def render_ground_view(
    town: Town,
    cam_en_m,
    heading_rad: float,
    cam_height_m: float,
    K: np.ndarray,
    hw: tuple[int, int],
    objects: bool = True,
):
    """Ray-march a ground view of `town`.

    Args:
      cam_en_m: (2,) camera centre, E/N metres. heading_rad: optical axis heading (0 = east, CCW).
      cam_height_m: camera height above the ground plane. K: (3, 3) intrinsics (no skew) for an
      image of hw = (H, W) pixels. objects: False renders the bare ground plane (flat world).
    Returns: dict with ``rgb`` (H, W, 3) float32 linear albedo in [0, 1], ``depth`` (H, W) float32
      metres along the optical axis (inf for sky), ``kind`` (H, W) uint8 (SKY/GROUND/OBJECT/CANOPY),
      ``ground_en`` (H, W, 2) float64 E/N of each pixel's ground-plane point (nan above the
      horizon).
    """
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or abs(K[0, 1]) > 1e-9 or np.any(K[2] != (0, 0, 1)):
        raise ValueError(f"K must be a (3, 3) pinhole matrix without skew, got {K.tolist()}")
    H, W = int(hw[0]), int(hw[1])
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    hc = float(cam_height_m)
    ce, cn = float(cam_en_m[0]), float(cam_en_m[1])
    fwd = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    right = np.array([math.sin(heading_rad), -math.cos(heading_rad)])
    L = town.layers

    rgb = np.zeros((H, W, 3), np.float32)
    depth = np.full((H, W), np.inf, np.float32)
    kind = np.zeros((H, W), np.uint8)

    # ---- ground plane, exact per pixel
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    below = vv > cy + 1e-6
    zg = np.where(below, hc * fy / np.maximum(vv - cy, 1e-9), np.nan)
    xg = zg * (uu - cx) / fx
    ge = ce + zg * fwd[0] + xg * right[0]
    gn = cn + zg * fwd[1] + xg * right[1]
    r, c = town.en_to_rc(ge, gn)
    vals, ok = bilinear_sample(
        L["ground_albedo"], np.nan_to_num(r, nan=-1), np.nan_to_num(c, nan=-1)
    )
    far_col = L["ground_albedo"][::16, ::16].reshape(-1, 3).mean(0)
    vals[below & ~ok] = far_col
    rgb[below] = vals[below]
    depth[below] = zg[below]
    kind[below] = GROUND
    out = {"rgb": rgb, "depth": depth, "kind": kind, "ground_en": np.stack([ge, gn], -1)}
    if not objects:
        return out

    # ---- solid objects, column-wise front to back
    z = depth_steps()
    xr = (np.arange(W) - cx) / fx
    pe = ce + z[:, None] * (fwd[0] + xr[None, :] * right[0])
    pn = cn + z[:, None] * (fwd[1] + xr[None, :] * right[1])
    ri, ci, okc = _lookup_nearest(town, pe, pn)
    O = np.where(okc, L["obj_height"][ri, ci], 0.0)
    big = 1e9
    r_obj = np.where(O > 0, cy + fy * (hc - O) / z[:, None], big)
    ymin_incl = np.minimum.accumulate(r_obj, axis=0)
    ymin_prev = np.vstack([np.full((1, W), big), ymin_incl[:-1]])
    r_gnd = cy + fy * hc / z
    top = np.clip(np.ceil(r_obj), 0, H).astype(np.int64)
    bot = np.ceil(np.minimum(np.minimum(ymin_prev, r_gnd[:, None]), H)).astype(np.int64)
    seg, rows = _expand_segments(top, bot, W)
    if seg.size:
        s_i, u_i = np.divmod(seg, W)
        rr, cc = ri[s_i, u_i], ci[s_i, u_i]
        zs = z[s_i]
        h = hc - (rows - cy) * zs / fy  # height of the pixel's ray at the hit depth
        o_here = O[s_i, u_i]
        o_prev = np.where(s_i > 0, O[np.maximum(s_i - 1, 0), u_i], 0.0)
        on_top = o_prev >= o_here - 0.01  # the ray came over this object's top surface
        col = _object_colors(town, L, rr, cc, pe[s_i, u_i], pn[s_i, u_i], h, o_here, on_top)
        rgb[rows, u_i] = col
        depth[rows, u_i] = zs
        kind[rows, u_i] = OBJECT

    # ---- canopies: floating bands, nearest wins, drawn where nearer than what is there
    T = np.where(okc, L["canopy_top"][ri, ci], 0.0)
    B = np.where(okc, L["canopy_bottom"][ri, ci], 0.0)
    has = T > 0
    if np.any(has):
        ct = np.where(has, np.clip(np.ceil(cy + fy * (hc - T) / z[:, None]), 0, H), 0).astype(
            np.int64
        )
        cb_real = cy + fy * (hc - B) / z[:, None]
        cb = np.where(has, np.ceil(np.minimum(np.minimum(cb_real, ymin_prev), H)), 0).astype(
            np.int64
        )
        seg, rows = _expand_segments(ct, cb, W)
        if seg.size:
            s_i, u_i = np.divmod(seg, W)
            pix = rows * W + u_i
            _, first = np.unique(pix, return_index=True)
            s_i, u_i, rows = s_i[first], u_i[first], rows[first]
            zs = z[s_i]
            nearer = zs < depth[rows, u_i]
            s_i, u_i, rows, zs = s_i[nearer], u_i[nearer], rows[nearer], zs[nearer]
            rr, cc = ri[s_i, u_i], ci[s_i, u_i]
            h = hc - (rows - cy) * zs / fy
            t_, b_ = T[s_i, u_i], B[s_i, u_i]
            frac = np.clip((h - b_) / np.maximum(t_ - b_, 1e-3), 0, 1)
            leaf = value_noise(pe[s_i, u_i] * 3 + h, pn[s_i, u_i] * 3 - h, 0.35, 11)
            shade = (0.5 + 0.55 * frac) * (0.75 + 0.5 * leaf)
            rgb[rows, u_i] = L["top_albedo"][rr, cc] * shade[:, None].astype(np.float32)
            depth[rows, u_i] = zs
            kind[rows, u_i] = CANOPY
    return out


def _object_colors(town, L, rr, cc, pe, pn, h, o_here, on_top):
    """Colours of object pixels: tops from the top-albedo raster, sides by object type."""
    otype = L["obj_type"][rr, cc]
    side = L["obj_color"][rr, cc].astype(np.float32)
    top = L["top_albedo"][rr, cc]
    a, b = town.street_coords(pe, pn)
    s = a + b  # coordinate along an axis-aligned wall
    col = side.copy()
    bld = otype == OBJ_BUILDING
    if np.any(bld):
        hf = np.mod(h[bld], 3.0)
        win = (hf > 0.9) & (hf < 2.2) & (np.mod(s[bld], 3.2) > 0.7) & (np.mod(s[bld], 3.2) < 2.3)
        win &= h[bld] > 0.4
        cornice = hf < 0.18
        f = side[bld] * (0.9 + 0.2 * value_noise(s[bld], h[bld], 1.3, 5)[:, None]).astype(
            np.float32
        )
        f[cornice] *= 0.8
        f[win] = np.array([0.13, 0.16, 0.2], np.float32) * (
            0.8 + 0.4 * value_noise(s[bld], h[bld], 4, 9)[win, None]
        )
        parapet = h[bld] > o_here[bld] - 0.4
        f[parapet] *= 0.7
        col[bld] = f
    car = otype == OBJ_CAR
    if np.any(car):
        c = side[car]
        hc = h[car]
        c[(hc > 0.95) & (hc < 1.4)] = np.array([0.08, 0.1, 0.13], np.float32)
        c[hc < 0.35] = np.array([0.04, 0.04, 0.04], np.float32)
        col[car] = c
    tr = otype == OBJ_TRUNK
    if np.any(tr):
        col[tr] = side[tr] * (0.7 + 0.5 * value_noise(s[tr] * 4, h[tr] * 0.5, 0.3, 3))[
            :, None
        ].astype(np.float32)
    kerb = otype == OBJ_KERB
    if np.any(kerb):
        col[kerb] = side[kerb]
    col[on_top] = top[on_top]
    return col


# ----------------------------------------------------------------------------------------------
# Photometric pipelines (the domain gap). Inputs linear float32 in [0, 1]; outputs uint8 RGB.


def _jpeg_roundtrip(rgb_u8: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb_u8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def satellite_photometric(
    top: np.ndarray, sat_height: np.ndarray, mpp: float, rng: np.random.Generator
) -> np.ndarray:
    """The orthophoto's look: sun shadows, another day's colour balance, haze, blur, JPEG.

    Args: top (n, n, 3) float32 top albedo; sat_height (n, n) metres of what casts shadows;
      mpp metres per cell. Returns (n, n, 3) uint8.
    """
    az = rng.uniform(0, 2 * math.pi)  # direction towards the sun, from east, CCW
    el = math.radians(rng.uniform(35, 65))
    shadow = np.zeros(sat_height.shape, bool)
    hmax = float(sat_height.max())
    steps = int(min(hmax / math.tan(el) / mpp, 120))
    dc, dr = math.cos(az), -math.sin(az)  # towards the sun in (col, row)
    n = sat_height.shape[0]
    for k in range(1, steps + 1):
        oc, orow = int(round(k * dc)), int(round(k * dr))
        rise = k * mpp * math.tan(el)
        src = sat_height[max(orow, 0) : n + min(orow, 0), max(oc, 0) : n + min(oc, 0)]
        dst = (slice(max(-orow, 0), n + min(-orow, 0)), slice(max(-oc, 0), n + min(-oc, 0)))
        shadow[dst] |= src - rise > sat_height[dst] + 0.05
    soft = cv2.GaussianBlur(shadow.astype(np.float32), (0, 0), 0.8)
    img = top * (1.0 - 0.5 * soft[..., None])
    gains = rng.uniform(0.85, 1.15, 3).astype(np.float32)
    img = np.clip(img * gains * rng.uniform(0.9, 1.2), 0, 1) ** rng.uniform(0.8, 1.15)
    haze = rng.uniform(0.0, 0.15)
    img = img * (1 - haze) + haze * np.array([0.62, 0.66, 0.72], np.float32)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), rng.uniform(0.5, 0.9))
    u8 = np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)
    return _jpeg_roundtrip(u8, int(rng.integers(60, 86)))


def ground_photometric(view: dict, rng: np.random.Generator, detail_seed: int) -> np.ndarray:
    """The car camera's look: world-anchored fine texture, sky, exposure, white balance, gamma,
    vignetting, haze with depth, blur, sensor noise, JPEG. Returns (H, W, 3) uint8."""
    rgb = view["rgb"].copy()
    kind = view["kind"]
    H, W = kind.shape
    g = kind == 1
    if np.any(g):
        en = view["ground_en"][g]
        d = value_noise(en[:, 0], en[:, 1], 0.06, detail_seed) + 0.6 * value_noise(
            en[:, 0], en[:, 1], 0.4, detail_seed + 1
        )
        rgb[g] *= (0.82 + 0.22 * d)[:, None].astype(np.float32)
    sky_top = np.array([0.35, 0.5, 0.8], np.float32) * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    sky_hor = np.array([0.8, 0.85, 0.9], np.float32)
    t = np.clip(np.arange(H, dtype=np.float32) / max(H * 0.5, 1), 0, 1)[:, None, None]
    sky = sky_top * (1 - t) + sky_hor * t
    s = kind == 0
    rgb[s] = np.broadcast_to(sky, (H, W, 3))[s]
    depth = np.where(np.isfinite(view["depth"]), view["depth"], 1e4)
    haze = (1 - np.exp(-depth / rng.uniform(250, 500)))[..., None].astype(np.float32)
    rgb = rgb * (1 - haze) + sky_hor * haze
    rgb = rgb * rng.uniform(0.8, 1.25) * rng.uniform(0.9, 1.1, 3).astype(np.float32)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    rr = ((xx - W / 2) / (W / 2)) ** 2 + ((yy - H / 2) / (W / 2)) ** 2
    rgb *= (1 - rng.uniform(0.05, 0.2) * rr)[..., None]
    rgb = np.clip(rgb, 0, 1) ** rng.uniform(0.85, 1.15)
    rgb = cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), rng.uniform(0.4, 0.9))
    rgb += rng.normal(0, 1.5 / 255, rgb.shape).astype(np.float32)
    u8 = np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8)
    return _jpeg_roundtrip(u8, int(rng.integers(70, 96)))
