"""The 3-DoF pose: one type with named, unit-bearing fields, one bare-array order, every conversion.

A pose is the camera's offset from the prior (the satellite tile's centre), expressed in the
camera's own heading frame (frames: :mod:`hiacc_jax.geometry`; spec §2.4):

* ``lon_m``       longitudinal shift, metres, positive forward;
* ``lat_m``       lateral shift, metres, **positive to the vehicle's left**;
* ``heading_deg`` heading offset, degrees, counter-clockwise as displayed on the tile.

Where a bare array must be used (inside jit, in files, in the optimizer's state) the order is
always :data:`POSE_ORDER` = ``(lon, lat, heading)``, whatever the units:

* metric, ``(..., 3)`` = ``(lon_m, lat_m, heading_deg)``: :meth:`Pose.as_array`;
* the geometry's metric form ``(lon_m, lat_m, heading_rad)``: :meth:`Pose.as_geometry`;
* normalised ``ξ = (ŝu, ŝv, θ̂)`` = metric / :class:`PoseScale` (the LM's unknowns, the data
  readers' ``pose`` labels, the paper's loss): :meth:`Pose.to_normalized`.

Every field may be a scalar or an array of any (common) shape: a batch, a batch of iterates. Pose
is a ``NamedTuple``, hence a JAX pytree; the methods work on numpy arrays (and then return numpy)
and on JAX arrays or tracers (and then return JAX arrays), so this module does not import JAX.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

#: The order of every bare pose array in the project: longitudinal, lateral, heading.
POSE_ORDER = ("lon", "lat", "heading")


def _xp(*values):
    """The array module of ``values``: ``jax.numpy`` if any is a JAX array or tracer, else numpy."""
    for v in values:
        if type(v).__module__.split(".")[0] in ("jax", "jaxlib"):
            import jax.numpy as jnp

            return jnp
    return np


def _split(array, what: str):
    xp = _xp(array)
    a = xp.asarray(array)
    if a.ndim < 1 or a.shape[-1] != 3:
        raise ValueError(
            f"{what} must have shape (..., 3) in the order {POSE_ORDER}, got {a.shape}"
        )
    return a[..., 0], a[..., 1], a[..., 2]


class PoseScale(NamedTuple):
    """Metric size of one normalised unit per degree of freedom (the search ranges, spec §2.4).

    A zero range fixes that degree of freedom: it normalises to 0."""

    lon_m: float
    lat_m: float
    heading_deg: float

    @classmethod
    def of(cls, cfg: Any) -> PoseScale:
        """The scale of an :class:`~hiacc_jax.config.LMConfig` (or anything with its range
        fields: ``shift_range_lon_m``, ``shift_range_lat_m``, ``rotation_range_deg``)."""
        return cls(
            float(cfg.shift_range_lon_m),
            float(cfg.shift_range_lat_m),
            float(cfg.rotation_range_deg),
        )

    def as_array(self, dtype=np.float32, heading_unit: str = "deg", xp=np):
        """``(lon_m, lat_m, heading)`` as a (3,) array; ``heading_unit`` ``"deg"`` or ``"rad"``."""
        if heading_unit not in ("deg", "rad"):
            raise ValueError(f"heading_unit must be 'deg' or 'rad', got {heading_unit!r}")
        h = self.heading_deg if heading_unit == "deg" else math.radians(self.heading_deg)
        return xp.asarray([self.lon_m, self.lat_m, h], dtype=dtype)


class Pose(NamedTuple):
    """Camera pose relative to the prior: longitudinal / lateral metres, heading degrees."""

    lon_m: Any
    lat_m: Any
    heading_deg: Any

    # Bare arrays ------------------------------------------------------------------------------
    @classmethod
    def from_array(cls, array) -> Pose:
        """From ``(..., 3)`` = ``(lon_m, lat_m, heading_deg)`` (:data:`POSE_ORDER`)."""
        return cls(*_split(array, "a metric pose array"))

    def as_array(self):
        """``(..., 3)`` = ``(lon_m, lat_m, heading_deg)`` (:data:`POSE_ORDER`)."""
        xp = _xp(*self)
        return xp.stack(xp.broadcast_arrays(*map(xp.asarray, self)), axis=-1)

    @property
    def heading_rad(self):
        return self.heading_deg * (math.pi / 180.0)

    @classmethod
    def from_geometry(cls, array) -> Pose:
        """From the geometry's metric form ``(..., 3)`` = ``(lon_m, lat_m, heading_rad)``."""
        lon, lat, h = _split(array, "a geometry pose array")
        return cls(lon, lat, h * (180.0 / math.pi))

    def as_geometry(self):
        """The geometry's metric form ``(..., 3)`` = ``(lon_m, lat_m, heading_rad)``
        (:mod:`hiacc_jax.geometry`, :mod:`hiacc_jax.projection`)."""
        return Pose(self.lon_m, self.lat_m, self.heading_rad).as_array()

    # Normalised units --------------------------------------------------------------------------
    @classmethod
    def from_normalized(cls, xi, scale: PoseScale) -> Pose:
        """From the normalised ``ξ = (ŝu, ŝv, θ̂)`` ``(..., 3)`` (the LM's unknowns)."""
        u, v, t = _split(xi, "a normalised pose array")
        return cls(u * scale.lon_m, v * scale.lat_m, t * scale.heading_deg)

    def to_normalized(self, scale: PoseScale):
        """``ξ = (ŝu, ŝv, θ̂)`` ``(..., 3)``; a zero range maps to 0 (a fixed DoF)."""
        xp = _xp(*self)

        def div(x, s):
            return xp.asarray(x) / s if s != 0 else xp.zeros_like(xp.asarray(x))

        return Pose(
            div(self.lon_m, scale.lon_m),
            div(self.lat_m, scale.lat_m),
            div(self.heading_deg, scale.heading_deg),
        ).as_array()

    # The satellite tile -------------------------------------------------------------------------
    def camera_px(self, meters_per_pixel, origin_px):
        """Camera centre ``(..., 2)`` = ``(u, v)`` (column, row) in the prior-aligned satellite map
        (the prior heading along ``+u``, ``+v`` the prior's right; spec §2.4):
        ``Δu = (lon cos h − lat sin h) / α``, ``Δv = −(lat cos h + lon sin h) / α``."""
        xp = _xp(*self)
        h = xp.asarray(self.heading_rad)
        c, s = xp.cos(h), xp.sin(h)
        du = (self.lon_m * c - self.lat_m * s) / meters_per_pixel
        dv = -(self.lat_m * c + self.lon_m * s) / meters_per_pixel
        return xp.stack(xp.broadcast_arrays(du + origin_px, dv + origin_px), axis=-1)

    @classmethod
    def from_camera_px(cls, uv, heading_deg, meters_per_pixel, origin_px) -> Pose:
        """Inverse of :meth:`camera_px` for a given heading: the pose whose camera centre is the
        map pixel ``uv`` ``(..., 2)``."""
        xp = _xp(uv, heading_deg)
        uv = xp.asarray(uv)
        du = (uv[..., 0] - origin_px) * meters_per_pixel
        dv = (uv[..., 1] - origin_px) * meters_per_pixel
        h = xp.asarray(heading_deg) * (math.pi / 180.0)
        c, s = xp.cos(h), xp.sin(h)
        # [du, dv] = [[c, -s], [-s, -c]] [lon, lat]; that matrix is its own inverse.
        return cls(c * du - s * dv, -s * du - c * dv, xp.asarray(heading_deg) + 0.0 * du)

    # Misc -----------------------------------------------------------------------------------------
    def __array__(self, dtype=None, copy=None):
        # A tuple of three (B,) fields would silently become a (3, B) array: refuse instead.
        raise TypeError(
            "a Pose has no implicit array form: use pose.as_array() (..., 3) in the order "
            f"{POSE_ORDER}, or the named fields lon_m / lat_m / heading_deg"
        )

    def __repr__(self) -> str:
        def f(x):
            shape = np.shape(x)
            try:
                return f"{float(x):.3f}" if shape == () else f"array{shape}"
            except TypeError:  # a tracer
                return f"traced{shape}"

        pairs = zip(self._fields, self, strict=True)
        fields = ", ".join(f"{name}={f(value)}" for name, value in pairs)
        return f"Pose({fields})"
