"""The data layer: numpy + OpenCV readers, writers and the loader; nothing here imports JAX.

* ``kitti_layout`` (paths and file formats of the KITTI cross-view layout) and ``kitti`` (the
  reader: aligned tiles, resized images, intrinsics, labels);
* ``ford_layout`` (paths, logs, the paper's frame ranges, the pose file), ``ford_calib`` (the
  calibration YAML) and ``ford`` (the reader); ``ford_rectify`` (the virtual level camera);
* ``satellite_tiles`` (tiles cut from one's own georeferenced orthophotos), ``loader`` (batches
  with thread prefetching), ``errors`` (the exceptions, each naming the file at fault);
* ``synthetic/`` (the procedural world and its KITTI-layout dataset writer).

Web-Mercator maths is :mod:`hiacc_jax.mercator`, the benchmark's constants
:mod:`hiacc_jax.constants`.
"""
