"""The pose type: one order, named fields, conversions that agree with the geometry."""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax import geometry
from hiacc_jax.config import LMConfig
from hiacc_jax.pose import POSE_ORDER, Pose, PoseScale

RNG = np.random.default_rng(0)
METRIC = np.stack(
    [RNG.uniform(-20, 20, 7), RNG.uniform(-20, 20, 7), RNG.uniform(-10, 10, 7)], axis=-1
)


def test_order_and_fields():
    assert POSE_ORDER == ("lon", "lat", "heading")
    p = Pose.from_array(METRIC)
    np.testing.assert_array_equal(p.lon_m, METRIC[:, 0])
    np.testing.assert_array_equal(p.lat_m, METRIC[:, 1])
    np.testing.assert_array_equal(p.heading_deg, METRIC[:, 2])
    np.testing.assert_array_equal(p.as_array(), METRIC)
    assert isinstance(p.as_array(), np.ndarray)


def test_normalisation_matches_the_ranges_and_lm_config():
    cfg = LMConfig(shift_range_lon_m=15.0, shift_range_lat_m=5.0, rotation_range_deg=8.0)
    scale = PoseScale.of(cfg)
    assert scale == (15.0, 5.0, 8.0)
    xi = Pose.from_array(METRIC).to_normalized(scale)
    np.testing.assert_allclose(xi, METRIC / [15.0, 5.0, 8.0], rtol=1e-12)
    back = Pose.from_normalized(xi, scale)
    np.testing.assert_allclose(back.as_array(), METRIC, rtol=1e-12)


def test_zero_range_normalises_to_zero():
    xi = Pose.from_array(METRIC).to_normalized(PoseScale(20.0, 20.0, 0.0))
    np.testing.assert_array_equal(xi[:, 2], 0.0)


def test_geometry_form_is_radians():
    g = Pose.from_array(METRIC).as_geometry()
    np.testing.assert_allclose(g[:, 2], np.deg2rad(METRIC[:, 2]))
    np.testing.assert_allclose(Pose.from_geometry(g).as_array(), METRIC, rtol=1e-12)


def test_camera_px_matches_geometry_and_inverts():
    mpp, origin = 0.39, 127.5
    p = Pose.from_array(METRIC)
    uv = p.camera_px(mpp, origin)
    # the geometry's projection of the ground point right below the camera
    below = jnp.asarray([[0.0, 1.65, 0.0]])
    ref = [
        geometry.sat_uv_from_ground_points(below, jnp.asarray(g, jnp.float32), mpp, origin, 1.65)[0]
        for g in p.as_geometry()
    ]
    np.testing.assert_allclose(uv, np.asarray(ref), rtol=1e-5, atol=1e-4)
    back = Pose.from_camera_px(uv, p.heading_deg, mpp, origin)
    np.testing.assert_allclose(back.as_array(), METRIC, atol=1e-9)


def test_left_is_positive_lateral_and_up_the_map_at_zero_heading():
    # Heading 0: the prior heading is +u (right on the map); +v is the vehicle's right.
    u, v = Pose(0.0, 2.0, 0.0).camera_px(1.0, 0.0)
    assert u == pytest.approx(0.0) and v == pytest.approx(-2.0)  # left = up the map (−v)
    u, v = Pose(3.0, 0.0, 0.0).camera_px(1.0, 0.0)
    assert u == pytest.approx(3.0) and v == pytest.approx(0.0)  # forward = +u
    # CCW heading of 90° as displayed: forward points up the map (−v).
    u, v = Pose(3.0, 0.0, 90.0).camera_px(1.0, 0.0)
    assert u == pytest.approx(0.0, abs=1e-12) and v == pytest.approx(-3.0)


def test_is_a_pytree_under_jit_and_vmap():
    scale = PoseScale(20.0, 20.0, 10.0)

    @jax.jit
    def f(xi):
        p = Pose.from_normalized(xi, scale)
        return Pose(p.lon_m + 1.0, p.lat_m, p.heading_deg), p.camera_px(0.5, 10.0)

    xi = jnp.asarray(METRIC / np.array([20.0, 20.0, 10.0]), jnp.float32)
    pose, uv = f(xi)
    assert isinstance(pose, Pose) and isinstance(pose.lon_m, jax.Array)
    np.testing.assert_allclose(np.asarray(pose.lon_m), METRIC[:, 0] + 1.0, rtol=1e-5)
    per = jax.vmap(lambda x: Pose.from_normalized(x, scale).as_array())(xi)
    np.testing.assert_allclose(np.asarray(per), METRIC, rtol=1e-5, atol=1e-5)
    assert uv.shape == (7, 2)


def test_repr_names_fields_and_survives_tracing():
    assert repr(Pose(1.0, -2.0, 3.0)) == "Pose(lon_m=1.000, lat_m=-2.000, heading_deg=3.000)"
    seen = []
    jax.jit(lambda x, y: seen.append(repr(Pose(x, y, y))) or x)(jnp.ones(()), jnp.ones(2))
    assert seen == ["Pose(lon_m=traced(), lat_m=array(2,), heading_deg=array(2,))"]


def test_no_implicit_array_form():
    # np.asarray of a tuple of (B,) fields would give (3, B): the classic silent lat/lon mix-up.
    pose = Pose.from_array(METRIC)
    with pytest.raises(TypeError, match="as_array"):
        np.asarray(pose)
    with pytest.raises(TypeError, match="as_array"):
        np.stack([pose, pose])
    with pytest.raises(TypeError, match="as_array"):
        jnp.asarray(pose)
    assert jax.tree_util.tree_map(lambda x: x * 2, pose).lon_m[0] == 2 * METRIC[0, 0]


def test_bad_shapes_name_the_order():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\).*lon"):
        Pose.from_array(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="heading_unit"):
        PoseScale(1, 1, 1).as_array(heading_unit="grad")


def test_pose_module_does_not_import_jax():
    code = "import sys, hiacc_jax.pose; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stdout + out.stderr
