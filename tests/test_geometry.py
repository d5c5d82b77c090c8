"""Geometry: golden cases, frames and signs, Jacobians (jacfwd vs analytic vs finite
differences)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hiacc_jax import constants, geometry
from hiacc_jax.pose import Pose, PoseScale

ALPHA = 0.2  # m/px
ORIGIN = 100.0


def uv_of(xyz, pose_m):
    return geometry.sat_uv_from_ground_points(
        jnp.asarray(xyz, jnp.float32), jnp.asarray(pose_m, jnp.float32), ALPHA, ORIGIN
    )


def test_signs_of_the_satellite_projection_at_the_prior():
    # A point 10 m straight ahead of the camera lies along +u; 3 m to the camera's right along +v.
    ahead = uv_of([[0.0, 1.65, 10.0]], [0, 0, 0])[0]
    right = uv_of([[3.0, 1.65, 5.0]], [0, 0, 0])[0]
    np.testing.assert_allclose(np.asarray(ahead), [ORIGIN + 10 / ALPHA, ORIGIN], atol=1e-4)
    np.testing.assert_allclose(
        np.asarray(right), [ORIGIN + 5 / ALPHA, ORIGIN + 3 / ALPHA], atol=1e-4
    )


def test_longitudinal_lateral_and_heading_signs():
    point_under_camera = [[0.0, 1.65, 0.0]]
    # su > 0 moves the camera forward (+u); sv > 0 moves it to its LEFT (-v).
    fwd = uv_of(point_under_camera, [4.0, 0, 0])[0]
    left = uv_of(point_under_camera, [0, 2.0, 0])[0]
    np.testing.assert_allclose(np.asarray(fwd), [ORIGIN + 4 / ALPHA, ORIGIN], atol=1e-4)
    np.testing.assert_allclose(np.asarray(left), [ORIGIN, ORIGIN - 2 / ALPHA], atol=1e-4)
    # A positive heading turns counter-clockwise as displayed: the view axis rotates from +u to -v.
    h = np.radians(90.0)
    ahead = uv_of([[0.0, 1.65, 10.0]], [0, 0, h])[0]
    np.testing.assert_allclose(np.asarray(ahead), [ORIGIN, ORIGIN - 10 / ALPHA], atol=1e-3)
    np.testing.assert_allclose(
        np.asarray(geometry.camera_forward_px(jnp.float32(h))), [0, -1], atol=1e-6
    )


def test_camera_position_matches_the_projection_of_the_point_below_the_camera():
    rng = np.random.default_rng(0)
    for _ in range(10):
        pose = rng.uniform([-20, -20, -0.3], [20, 20, 0.3]).astype(np.float32)
        below_camera = uv_of([[0.0, 1.65, 0.0]], pose)[0]
        pos = Pose.from_geometry(jnp.asarray(pose)).camera_px(ALPHA, ORIGIN)
        np.testing.assert_allclose(np.asarray(pos), np.asarray(below_camera), atol=1e-3)


def test_normalise_round_trip_and_fixed_dof():
    pose = jnp.asarray([3.0, -4.0, 0.1])  # the geometry's form: metres, metres, radians
    scale = PoseScale(20.0, 20.0, 10.0)
    norm = Pose.from_geometry(pose).to_normalized(scale)
    np.testing.assert_allclose(np.asarray(norm), [0.15, -0.2, 0.1 / np.radians(10)], rtol=1e-6)
    back = Pose.from_normalized(norm, scale).as_geometry()
    np.testing.assert_allclose(np.asarray(back), pose, rtol=1e-6)
    assert float(Pose.from_geometry(pose).to_normalized(scale._replace(heading_deg=0.0))[2]) == 0.0


def test_ground_plane_points_lie_on_the_plane_and_reproject():
    K = np.array([[120.0, 0, 63.5], [0, 110.0, 15.2], [0, 0, 1]], np.float32)
    xyz, below = geometry.ground_plane_points(jnp.asarray(K), (32, 128), 1.65)
    xyz, below = np.asarray(xyz), np.asarray(below)
    assert xyz.shape == (32, 128, 3)
    v = np.arange(32)[:, None] * np.ones((1, 128))
    np.testing.assert_array_equal(below, v > K[1, 2])
    np.testing.assert_allclose(xyz[below][:, 1], 1.65, rtol=1e-6)
    proj = xyz[below] @ K.T
    u_grid, v_grid = np.meshgrid(np.arange(128), np.arange(32))
    np.testing.assert_allclose(proj[:, 0] / proj[:, 2], u_grid[below], atol=1e-3)
    np.testing.assert_allclose(proj[:, 1] / proj[:, 2], v_grid[below], atol=1e-3)


def test_cell_centre_intrinsics_are_consistent_with_pooling():
    # A feature cell j of a stride-s map covers image pixels s*j .. s*j+s-1, centred at s*j+(s-1)/2.
    K = jnp.asarray(constants.REFERENCE_K_256x1024, jnp.float32)
    for s in (2, 4, 8):
        K_l = np.asarray(geometry.scale_intrinsics(K, (256, 1024), (256 // s, 1024 // s), True))
        j = np.array([0.0, 5.0, 17.0])
        x_image = s * j + (s - 1) / 2
        ray_image = (x_image - float(K[0, 2])) / float(K[0, 0])
        ray_level = (j - K_l[0, 2]) / K_l[0, 0]
        np.testing.assert_allclose(ray_level, ray_image, rtol=1e-5, atol=1e-7)
    plain = np.asarray(geometry.scale_intrinsics(K, (256, 1024), (32, 128), False))
    np.testing.assert_allclose(plain[0, 2], float(K[0, 2]) / 8, rtol=1e-6)


def test_satellite_origin_conventions():
    assert geometry.satellite_origin_px(64, "center") == 31.5
    assert geometry.satellite_origin_px(64, "reference") == 32.0
    with pytest.raises(ValueError, match="origin"):
        geometry.satellite_origin_px(64, "corner")


def test_jacfwd_equals_analytic_equals_finite_differences():
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        xyz = jnp.asarray(
            np.c_[rng.uniform(-10, 10, 50), np.full(50, 1.65), rng.uniform(2, 40, 50)]
        )
        scale = (20.0, 20.0, np.radians(10.0))
        pose_n = jnp.asarray([0.3, -0.2, 0.5])

        rad_scale = PoseScale(20.0, 20.0, 10.0).as_array(jnp.float64, heading_unit="rad", xp=jnp)

        def f(p):
            pm = p * rad_scale
            return geometry.sat_uv_from_ground_points(xyz, pm, 0.39, 128.0)

        jac = np.asarray(jax.jacfwd(f)(pose_n))  # (50, 2, 3)
        pm = pose_n * rad_scale
        analytic = np.asarray(geometry.sat_uv_jacobian_analytic(xyz, pm, 0.39, scale))
        eps = 1e-6
        fd = np.stack(
            [
                (np.asarray(f(pose_n + eps * e)) - np.asarray(f(pose_n - eps * e))) / (2 * eps)
                for e in np.eye(3)
            ],
            axis=-1,
        )
        np.testing.assert_allclose(jac, analytic, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-6)


def test_ground_to_satellite_inverts_satellite_to_ground():
    K = np.array([[145.7, 0, 124.06], [0, 120.7, 31.25], [0, 0, 1]], np.float32)
    pose = jnp.asarray([3.0, -2.0, np.radians(7.0)], jnp.float32)
    alpha, origin, A = 0.78, 63.5, 128
    uv_grd, in_front = geometry.ground_uv_from_sat_grid((A, A), jnp.asarray(K), pose, alpha, origin)
    uv_grd, in_front = np.asarray(uv_grd), np.asarray(in_front)
    # Back-project the ground pixels onto the plane and project them to the satellite again.
    pts = uv_grd[in_front]
    ray = np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(K).T
    xyz = ray * (1.65 / ray[:, 1:2])
    back = np.asarray(
        geometry.sat_uv_from_ground_points(jnp.asarray(xyz, jnp.float32), pose, alpha, origin)
    )
    v, u = np.meshgrid(np.arange(A), np.arange(A), indexing="ij")
    np.testing.assert_allclose(back, np.c_[u[in_front], v[in_front]], atol=2e-2)
    # Points behind the camera are flagged, not projected.
    assert 0 < in_front.mean() < 1
