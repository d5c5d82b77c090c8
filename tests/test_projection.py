"""The public warps `project_sat_to_grd` / `project_grd_to_sat`, and their agreement with the
data."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from lm_scenes import texture

from hiacc_jax import constants, geometry, project_grd_to_sat, project_sat_to_grd
from hiacc_jax.pose import Pose

K_64x256 = np.asarray(
    geometry.scale_intrinsics(
        jnp.asarray(constants.REFERENCE_K_256x1024), constants.GRD_IMAGE_HW, (64, 256), True
    )
)
MPP = constants.KITTI_SAT_METERS_PER_PIXEL * 512 / 128


@pytest.mark.parametrize("channels", [1, 3, 7])
def test_any_channel_count_shapes_and_mask(channels):
    sat = np.random.default_rng(0).uniform(size=(128, 128, channels)).astype(np.float32)
    values, valid = project_sat_to_grd(
        sat, K_64x256, (64, 256), (0.0, 0.0, 0.0), meters_per_pixel=MPP
    )
    assert values.shape == (64, 256, channels) and valid.shape == (64, 256)
    valid = np.asarray(valid)
    # Nothing above the horizon, something below it, zeros where invalid.
    horizon_row = int(np.ceil(K_64x256[1, 2]))
    assert not valid[:horizon_row].any() and valid[horizon_row + 5 :].any()
    assert np.all(np.asarray(values)[~valid] == 0)


def test_straight_ahead_pixels_sample_the_map_ahead_of_the_camera():
    # A map that is 1 ahead of the prior (+u half) and 0 behind: the lower image is 1 where valid.
    sat = np.zeros((128, 128, 1), np.float32)
    sat[:, 64:] = 1.0
    values, valid = project_sat_to_grd(
        sat, K_64x256, (64, 256), (0.0, 0.0, 0.0), meters_per_pixel=MPP
    )
    assert np.all(np.asarray(values)[np.asarray(valid)] > 0.99)
    # Turned by 180 degrees, the camera looks at the 0 half.
    values, valid = project_sat_to_grd(
        sat, K_64x256, (64, 256), (0.0, 0.0, 180.0), meters_per_pixel=MPP
    )
    assert np.all(np.asarray(values)[np.asarray(valid)] < 0.01)


def test_ground_to_satellite_undoes_satellite_to_ground():
    sat = texture(128, seed=3)
    pose = (2.0, -1.5, 4.0)
    grd, _ = project_sat_to_grd(sat, K_64x256, (64, 256), pose, meters_per_pixel=MPP)
    back, valid = project_grd_to_sat(np.asarray(grd), K_64x256, 128, pose, meters_per_pixel=MPP)
    back, valid = np.asarray(back), np.asarray(valid)
    # Compare where the satellite point is seen well (below the horizon rows, inside the view).
    grd_valid = np.asarray(
        project_sat_to_grd(
            np.ones((128, 128, 1), np.float32), K_64x256, (64, 256), pose, meters_per_pixel=MPP
        )[0]
    )[..., 0]
    seen, _ = project_grd_to_sat(grd_valid[..., None], K_64x256, 128, pose, meters_per_pixel=MPP)
    # Near the camera the ground view samples the map finely enough for the round trip.
    cam = np.asarray(Pose(2.0, -1.5, 4.0).camera_px(MPP, 63.5))
    v, u = np.mgrid[:128, :128]
    near = np.hypot(u - cam[0], v - cam[1]) * MPP < 15.0
    good = valid & near & (np.asarray(seen)[..., 0] > 0.999)
    assert good.sum() > 100
    err = np.abs(back - sat)[good].mean()
    assert err < 0.15 * np.abs(sat).mean(), err


def test_argument_errors_name_the_problem():
    with pytest.raises(ValueError, match="sat_map"):
        project_sat_to_grd(
            np.zeros((10, 12, 3)), K_64x256, (64, 256), (0, 0, 0), meters_per_pixel=MPP
        )
    with pytest.raises(ValueError, match="K"):
        project_sat_to_grd(
            np.zeros((10, 10, 3)), np.eye(2), (64, 256), (0, 0, 0), meters_per_pixel=MPP
        )
    with pytest.raises(ValueError, match="pose"):
        project_sat_to_grd(np.zeros((10, 10, 3)), K_64x256, (64, 256), (0, 0), meters_per_pixel=MPP)


def test_reader_labels_and_the_core_projection_agree_on_the_flat_synthetic_world(tmp_path):
    """Data ↔ core conventions: the KITTI reader's aligned tile, warped by `project_sat_to_grd` at
    the reader's label pose, reproduces the flat-world ground view; swapped or flipped axes do
    not."""
    from hiacc_jax.data import synthetic as syn
    from hiacc_jax.data.kitti import KittiCrossView
    from hiacc_jax.data.synthetic.town import TownConfig

    out = tmp_path / "flat"
    town = TownConfig(side_m=80.0, margin_m=52.0, road_spacing_m=(35.0, 50.0))
    syn.write_dataset(
        out, frames=8, seed=2, frames_per_drive=2, town=town, objects=False, photometric=False
    )
    errors = {"right": [], "swap": [], "lat_flip": [], "heading_flip": []}
    for split in ("test1_files.txt", "test2_files.txt"):
        ds = KittiCrossView(out, out / split, split="test", grd_hw=(128, 512))
        for i in range(len(ds)):
            item = ds[i]
            lon, lat, head = item["pose"] * np.array([20.0, 20.0, 10.0], np.float32)
            for name, pose in (
                ("right", (lon, lat, head)),
                ("swap", (lat, lon, head)),
                ("lat_flip", (lon, -lat, head)),
                ("heading_flip", (lon, lat, -head)),
            ):
                warped, valid = project_sat_to_grd(
                    item["sat"],
                    item["K"],
                    (128, 512),
                    pose,
                    meters_per_pixel=constants.KITTI_SAT_METERS_PER_PIXEL,
                )
                valid = np.asarray(valid)
                assert valid.mean() > 0.3
                errors[name].append(255 * np.abs(np.asarray(warped) - item["grd"])[valid].mean())
    right = np.mean(errors["right"])
    assert right < 8.0, errors
    for wrong in ("swap", "lat_flip", "heading_flip"):
        assert np.mean(errors[wrong]) > 1.5 * right, (wrong, errors)
