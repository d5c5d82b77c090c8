"""Ford camera calibration files: intrinsics and camera → body extrinsics (numpy + PyYAML).

The files (``<root>/Calibration-V2/V2``, see :mod:`hiacc_jax.data.ford_layout`) are YAML dumps of
ROS messages: ``camera<Name>Intrinsics.yaml`` a CameraInfo (``height``, ``width``, ``K`` as 9
numbers), ``camera<Name>_body.yaml`` a TransformStamped (``transform.translation.{x,y,z}`` metres,
``transform.rotation.{x,y,z,w}``), mapping camera points into the body frame (x forward, y right,
z down). OpenCV FileStorage YAML (``%YAML:1.0`` header, ``image_width``/``image_height`` and a
``camera_matrix: !!opencv-matrix`` with ``rows``, ``cols``, ``data``) and ROS camera_calibration
files (``camera_matrix: {rows, cols, data}``) are read too.

They are parsed with PyYAML's safe loader plus the OpenCV matrix tag and YAML 1.2 floats (``1e-05``
is a number here, as in the files' writers, not the string YAML 1.1 makes of it). A file that is
missing, is not YAML or lacks a field raises a :class:`~hiacc_jax.data.errors.DataError` naming it.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import yaml

from hiacc_jax.data.errors import CorruptFileError, MissingFileError
from hiacc_jax.data.ford_layout import calib_paths

# ----------------------------------------------------------------------------------------------
# YAML


class _CalibLoader(yaml.SafeLoader):
    """SafeLoader + ``!!opencv-matrix`` + floats written without a decimal point (``1e-05``)."""


_FLOAT_1_2 = re.compile(r"^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)$")
_CalibLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_1_2, list("-+0123456789."))


def _opencv_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> np.ndarray:
    m = loader.construct_mapping(node, deep=True)
    try:
        rows, cols, data = int(m["rows"]), int(m["cols"]), m["data"]
        return np.asarray(data, dtype=np.float64).reshape(rows, cols)
    except (KeyError, TypeError, ValueError) as e:
        raise yaml.constructor.ConstructorError(
            None,
            None,
            f"bad !!opencv-matrix (needs rows, cols and rows*cols data): {e}",
            node.start_mark,
        ) from e


_CalibLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _opencv_matrix)

# OpenCV writes "%YAML:1.0", which is not a YAML directive; it means "%YAML 1.0".
_OPENCV_HEADER = re.compile(r"\A%YAML:(\d+\.\d+)")


def parse_calib_yaml(text: str, source: str = "<string>"):
    """Parse the text of a calibration file into dicts, lists, scalars (and arrays for
    ``!!opencv-matrix``). Raises CorruptFileError naming ``source`` (and line, column)."""
    text = _OPENCV_HEADER.sub(r"%YAML \1", text)
    try:
        doc = yaml.load(text, Loader=_CalibLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        hint = ""
        if problem.startswith("mapping values are not allowed"):
            hint = " (a 'key: value' inside a scalar: check the indentation)"
        raise CorruptFileError(
            f"cannot parse calibration yaml {source}{where}: {problem}{hint}"
        ) from e
    if doc is None:
        raise CorruptFileError(f"cannot parse calibration yaml {source}: empty YAML document")
    return doc


def read_yaml_file(path: str):
    """`parse_calib_yaml` of the file at ``path`` (MissingFileError if there is none)."""
    if not os.path.isfile(path):
        raise MissingFileError(f"calibration file {path} does not exist")
    try:
        with open(path, encoding="utf-8", errors="strict") as f:
            text = f.read()
    except UnicodeDecodeError as e:
        raise CorruptFileError(f"calibration file {path} is not UTF-8 text: {e}") from e
    return parse_calib_yaml(text, source=path)


# ----------------------------------------------------------------------------------------------
# Rotations


def quat_wxyz_to_rotmat(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (w, x, y, z) → (3, 3) rotation matrix (float64, active rotation)."""
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def unit_quat(q: Sequence[float], what: str) -> np.ndarray:
    """``q`` (4,) normalised; CorruptFileError naming ``what`` unless finite with norm 1 ± 1 %."""
    q = np.asarray(q, dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not np.all(np.isfinite(q)) or abs(n - 1.0) > 1e-2:
        raise CorruptFileError(
            f"{what}: quaternion {q.tolist()} is not a unit quaternion (norm {n:.6g})"
        )
    return q / n


# ----------------------------------------------------------------------------------------------
# Calibration


@dataclass(frozen=True)
class FordCameraCalib:
    """Calibration of one Ford camera.

    K: (3, 3) pixel intrinsics for an image of ``image_hw`` (height, width) pixels.
    R_body_cam, t_body_cam_m: camera → body (x fwd, y right, z down), metres.
    """

    K: np.ndarray
    image_hw: tuple[int, int]
    R_body_cam: np.ndarray
    t_body_cam_m: np.ndarray


def _get(d, keys: Sequence[str], path: str):
    cur = d
    for k in keys:
        if not isinstance(cur, dict) or k not in cur:
            raise CorruptFileError(f"{path}: missing key '{'.'.join(keys)}'")
        cur = cur[k]
    return cur


def read_intrinsics_yaml(path: str) -> tuple[np.ndarray, tuple[int, int]]:
    """(K (3, 3) float64, (height, width)) from a ROS CameraInfo / camera_calibration yaml."""
    d = read_yaml_file(path)
    if not isinstance(d, dict):
        raise CorruptFileError(f"{path}: expected a mapping at the top level")
    k = None
    for key in ("K", "k", "camera_matrix"):
        if key in d:
            k = d[key]
            break
    if k is None:
        raise CorruptFileError(f"{path}: no camera matrix (key 'K', 'k' or 'camera_matrix')")
    if isinstance(k, dict):
        k = _get(k, ["data"], path)
    try:
        K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    except (ValueError, TypeError) as e:
        raise CorruptFileError(f"{path}: camera matrix must have 9 numbers, got {k!r}") from e
    hw = None
    for hk, wk in (("height", "width"), ("image_height", "image_width")):
        if hk in d and wk in d:
            hw = (d[hk], d[wk])
            break
    if hw is None or not all(isinstance(v, int) and v > 0 for v in hw):
        raise CorruptFileError(f"{path}: needs positive integer 'height' and 'width', got {hw!r}")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
        raise CorruptFileError(f"{path}: not a pinhole camera matrix: {K.tolist()}")
    return K, (int(hw[0]), int(hw[1]))


def read_extrinsics_yaml(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(R_body_cam (3, 3), t_body_cam_m (3,)) from a ROS TransformStamped yaml (camera → body)."""
    d = read_yaml_file(path)
    tr = _get(d, ["transform", "translation"], path)
    rot = _get(d, ["transform", "rotation"], path)
    try:
        t = np.array([float(_get(tr, [a], path)) for a in "xyz"])
        q = [float(_get(rot, [a], path)) for a in "wxyz"]
    except (TypeError, ValueError) as e:
        raise CorruptFileError(f"{path}: translation/rotation must be numbers: {e}") from e
    return quat_wxyz_to_rotmat(unit_quat(q, path)), t


def read_camera_calib(root: str, camera: str = "FL") -> FordCameraCalib:
    """Read ``Calibration-V2/V2/camera<Name>{Intrinsics,_body}.yaml`` under ``root``."""
    intrinsics, extrinsics = calib_paths(root, camera)
    K, hw = read_intrinsics_yaml(intrinsics)
    R, t = read_extrinsics_yaml(extrinsics)
    return FordCameraCalib(K=K, image_hw=hw, R_body_cam=R, t_body_cam_m=t)
