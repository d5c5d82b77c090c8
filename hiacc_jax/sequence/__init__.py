"""Sequence localization over a drive (paper §5: "resolve the longitudinal ambiguity with
sequences").

* :mod:`~hiacc_jax.sequence.kalman`: numpy only. Frames and units, oxts odometry and ground
  truth, the tile frame <-> world maps and the extended Kalman filter.
* :mod:`~hiacc_jax.sequence.drive`: the localizer over a test list, the estimates of each drive
  fused with its odometry, the covariance scale fitted on a validation list, the summaries.
* :mod:`~hiacc_jax.sequence.figures`: the figure of one fused drive (matplotlib; not imported
  here).

The names of the first two are importable from here. Tile-frame poses (estimates, labels,
errors) are :class:`hiacc_jax.pose.Pose`, their bare arrays (covariances, the estimates' arrays)
in :data:`hiacc_jax.pose.POSE_ORDER` = (lon, lat, heading); world poses, the filter's states,
are ``(E, N, ψ)`` arrays.
"""

from hiacc_jax.sequence.drive import (
    DriveResult,
    active_dofs,
    calibrate_covariance,
    error_correlation_time,
    error_correlation_times,
    error_summary,
    errors_record,
    format_table,
    frame_errors,
    fuse_drive,
    items_by_drive,
    localize_and_fuse,
    localize_items,
    open_split,
    per_drive_record,
    summarize,
)
from hiacc_jax.sequence.kalman import (
    CAMERA_FROM_IMU_FL_M,
    CHI2_3_999,
    FilterResult,
    KalmanConfig,
    Odometry,
    camera_pose_from_oxts,
    dead_reckoning,
    errors_in_camera_frame,
    estimate_to_world,
    local_en_from_latlon,
    odometry_from_oxts,
    parse_timestamps,
    predict,
    read_drive,
    rot2,
    run_filter,
    tile_prior_from_truth,
    uniform_prior_covariance,
    update,
    world_to_estimate,
    wrap_angle,
)

__all__ = [
    "CAMERA_FROM_IMU_FL_M",
    "CHI2_3_999",
    "DriveResult",
    "FilterResult",
    "KalmanConfig",
    "Odometry",
    "active_dofs",
    "calibrate_covariance",
    "error_correlation_time",
    "error_correlation_times",
    "camera_pose_from_oxts",
    "dead_reckoning",
    "error_summary",
    "errors_record",
    "errors_in_camera_frame",
    "estimate_to_world",
    "format_table",
    "frame_errors",
    "fuse_drive",
    "items_by_drive",
    "local_en_from_latlon",
    "localize_and_fuse",
    "localize_items",
    "odometry_from_oxts",
    "open_split",
    "parse_timestamps",
    "per_drive_record",
    "predict",
    "read_drive",
    "rot2",
    "run_filter",
    "summarize",
    "tile_prior_from_truth",
    "uniform_prior_covariance",
    "update",
    "world_to_estimate",
    "wrap_angle",
]
