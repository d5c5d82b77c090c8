"""Physical constants of the KITTI cross-view benchmark (reference spec §1).

Plain Python floats, importable without JAX (the data readers are numpy-only).
"""

from hiacc_jax.mercator import web_mercator_meters_per_pixel

#: Latitude used by the benchmark for every tile's metres-per-pixel (degrees).
KITTI_SAT_LATITUDE_DEG = 49.015
#: Google-maps zoom level and scale of the KITTI satellite tiles.
KITTI_SAT_ZOOM = 18
KITTI_SAT_SCALE = 2

#: Satellite metres per pixel of a 512-px KITTI tile (spec §1): 0.195828508653 m/px, the Web
#: Mercator ground resolution of the benchmark's tiles at its latitude.
KITTI_SAT_METERS_PER_PIXEL = web_mercator_meters_per_pixel(
    KITTI_SAT_LATITUDE_DEG, KITTI_SAT_ZOOM, KITTI_SAT_SCALE
)
#: Side of a satellite tile in pixels (file and processing side).
KITTI_SAT_SIDE_PX = 512
#: Side of a KITTI satellite tile in metres (512 px at 0.1958 m/px).
KITTI_SAT_EXTENT_M = KITTI_SAT_METERS_PER_PIXEL * KITTI_SAT_SIDE_PX

#: Camera height above the ground plane (metres).
CAMERA_HEIGHT_M = 1.65
#: Offset of the KITTI left colour camera from the GPS/IMU point: forward, right (metres).
CAMERA_GPS_SHIFT_FORWARD_M = 1.08
CAMERA_GPS_SHIFT_RIGHT_M = 0.26

#: Default search ranges: the prior is up to this far off (metres / degrees).
SHIFT_RANGE_LAT_M = 20.0
SHIFT_RANGE_LON_M = 20.0
ROTATION_RANGE_DEG = 10.0

#: Ground image size fed to the network and the size the reference assumes for raw frames.
GRD_IMAGE_HW = (256, 1024)
GRD_ORIGINAL_HW_REFERENCE = (375, 1242)

#: The reference's hard-coded S2GP intrinsics for a 256x1024 ground image (spec §1).
REFERENCE_K_256x1024 = (
    (582.9802, 0.0, 496.2420),
    (0.0, 482.7076, 125.0034),
    (0.0, 0.0, 1.0),
)


def meters_per_pixel(sat_side_px: int, tile_side_px: int = KITTI_SAT_SIDE_PX) -> float:
    """Metres per pixel of a satellite map of `sat_side_px` covering one KITTI tile (spec §1)."""
    return KITTI_SAT_METERS_PER_PIXEL * tile_side_px / sat_side_px
