"""The synthetic world: a procedural 2.5-D town rendered as satellite tiles and KITTI-like views.

The project's embedded default data (issue 3, item 4). A town (`town`) is a height field plus
albedo rasters: roads with lane markings, zebra crossings and raised sidewalks, buildings with
heights and window-textured facades, trees (canopy seen from above, trunk from the road), parked
cars, parks, fields and parking lots with texture at several scales; long straight repetitive
roads and a distinctive curved road. It is rendered two ways (`render`):

* satellite: north-up orthographic tiles (default 512 px at the benchmark's 0.195828508653 m/px)
  of the top albedo (roofs, car tops, canopies), with the satellite day's photometric pipeline
  (sun shadows, colour balance, haze, blur, JPEG), fixed per town;
* ground: the KITTI left colour camera (real calibration P_rect_02 at S_rect_02 = 1224x370,
  `calib`), 1.65 m above the ground, optical axis horizontal along the heading, ray-marched column
  by column, with a per-frame photometric pipeline (exposure, white balance, gamma, vignetting,
  haze, blur, noise, JPEG) and fine world-anchored ground texture the satellite lacks. Some parked
  cars are absent on the satellite's day.

Modules: `town` (layout and rasters), `noise` (the procedural textures' noise), `render` (both
views), `calib` (the camera), `world` (a town with its renderers, lat/lon and drives), `dataset`
(the KITTI-layout writer), `cli` (its command line, ``python -m hiacc_jax.data.synthetic OUT
--frames N --seed S``).

Python API (re-exported here): ``w = SyntheticWorld(seed)``; ``w.render_satellite(center_en_m,
side_px, mpp, objects=True, photometric=True)``; ``w.render_ground(camera_pose_from_gps(gps_en_m,
yaw), K, hw, objects=True, photometric=True, seed=frame_seed)``; ``w.sample_drive(rng,
n_frames)``; ``w.orthophoto()``; ``w.en_to_latlon`` / ``w.latlon_to_en``; ``write_dataset(out,
frames, seed, ...)``.
"""

from hiacc_jax.data.synthetic.calib import calibration_text, kitti_camera
from hiacc_jax.data.synthetic.cli import main
from hiacc_jax.data.synthetic.dataset import DAY_CROSS_AREA, DAY_SAME_AREA, oxts_line, write_dataset
from hiacc_jax.data.synthetic.town import TownConfig
from hiacc_jax.data.synthetic.world import (
    DEFAULT_TOWN,
    FRAME_DT_S,
    LATLON_MAPPING,
    SMALL_TOWN,
    CameraPose,
    Drive,
    SyntheticWorld,
    camera_pose_from_gps,
)

__all__ = [
    "DAY_CROSS_AREA",
    "DAY_SAME_AREA",
    "DEFAULT_TOWN",
    "FRAME_DT_S",
    "LATLON_MAPPING",
    "SMALL_TOWN",
    "CameraPose",
    "Drive",
    "SyntheticWorld",
    "TownConfig",
    "calibration_text",
    "camera_pose_from_gps",
    "kitti_camera",
    "main",
    "oxts_line",
    "write_dataset",
]
