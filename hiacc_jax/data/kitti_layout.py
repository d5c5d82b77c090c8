"""The on-disk layout of the KITTI cross-view benchmark: paths, file formats, readers and writers.

Layout (reference spec §3.1, §3.5; ``../shared/kitti_format/README.md``), relative to a root::

    raw_data/<day>/calib_cam_to_cam.txt
    raw_data/<day>/<drive>/image_02/data/<frame>.png     left colour camera, RGB
    raw_data/<day>/<drive>/oxts/data/<frame>.txt         one line of 30 numbers (OXTS_FIELDS)
    satmap/<day>/<drive>/<frame>.png                     512x512 north-up RGB tile centred on GPS

A split list names frames by the relative path ``<day>/<drive>/<frame>.png``; test lists add the
three normalised offsets ``ŝu ŝv θ̂`` (see :func:`read_split_file`).

The same module writes this layout (:func:`write_frame`, :func:`write_calib`,
:func:`write_split_file`), so the tests and the synthetic world produce exactly what the reader
reads. numpy + OpenCV only.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hiacc_jax.data.errors import CorruptFileError, MissingFileError, SplitFileError

#: The 30 fields of a KITTI oxts line, in file order.
OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw",
    "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au",
    "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)  # fmt: skip
#: Index of the heading (rad, 0 = east, counter-clockwise positive) in an oxts line.
OXTS_YAW_INDEX = OXTS_FIELDS.index("yaw")
#: Closed ranges of the oxts fields the project reads (the readers, satellite_tiles, sequence): a
#: value outside, or not finite, is refused naming the file and field. lat/lon: degrees on the
#: globe; yaw: KITTI writes [-π, π] rad, up to ±2π is let through for writers that do not wrap;
#: vf, vl (forward, leftward velocity): 100 m/s (360 km/h); wu (yaw rate): 10 rad/s (a car turns
#: at under 1 rad/s). The other fields are kept as read, unjudged.
OXTS_VALID_RANGES: dict[str, tuple[float, float]] = {
    "lat": (-90.0, 90.0),
    "lon": (-180.0, 180.0),
    "yaw": (-2 * math.pi, 2 * math.pi),
    "vf": (-100.0, 100.0),
    "vl": (-100.0, 100.0),
    "wu": (-10.0, 10.0),
}

CALIB_FILE_NAME = "calib_cam_to_cam.txt"


@dataclass(frozen=True)
class FramePaths:
    """Where the files of one frame live; `rel_path` is the list path `<day>/<drive>/<f>.png`."""

    rel_path: str
    day: str
    drive: str
    frame: str  # file stem, e.g. "0000000048"
    grd_png: Path
    oxts_txt: Path
    calib_txt: Path
    sat_png: Path


@dataclass(frozen=True)
class SplitEntry:
    """One line of a split list: the relative path, the test offsets (or None), the 1-based line."""

    rel_path: str
    offsets: tuple[float, float, float] | None
    line_no: int


def split_rel_path(rel_path: str) -> tuple[str, str, str]:
    """`<day>/<drive>/<frame>.png` -> (day, drive, frame stem). Raises ValueError if malformed."""
    parts = rel_path.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"expected '<day>/<drive>/<frame>.png', got {rel_path!r}")
    day, drive, file_name = parts
    stem, ext = os.path.splitext(file_name)
    if ext.lower() != ".png" or not stem:
        raise ValueError(f"expected a .png frame name in {rel_path!r}")
    return day, drive, stem


def frame_paths(root: str | os.PathLike, rel_path: str) -> FramePaths:
    """The four files of the frame `rel_path` under the dataset `root` (layout in module doc)."""
    root = Path(root)
    day, drive, stem = split_rel_path(rel_path)
    drive_dir = root / "raw_data" / day / drive
    return FramePaths(
        rel_path=rel_path,
        day=day,
        drive=drive,
        frame=stem,
        grd_png=drive_dir / "image_02" / "data" / f"{stem}.png",
        oxts_txt=drive_dir / "oxts" / "data" / f"{stem}.txt",
        calib_txt=root / "raw_data" / day / CALIB_FILE_NAME,
        sat_png=root / "satmap" / day / drive / f"{stem}.png",
    )


# ------------------------------------------------------------------------------------------------
# split lists


def read_split_file(path: str | os.PathLike, *, with_offsets: bool) -> list[SplitEntry]:
    """Parse a split list.

    Train lists (`with_offsets=False`): one relative path a line. Test lists (`with_offsets=True`):
    `path ŝu ŝv θ̂` separated by whitespace, the normalised labels in [-1, 1] (spec §3.1). Lines
    are stripped (no reliance on a trailing newline, unlike the reference, spec §14.15); blank lines
    are skipped, and so is a UTF-8 byte-order mark at the start (an editor's, not a character of
    the first path). A wrong field count, a malformed path, a non-number or an offset outside
    [-1, 1] raises :class:`SplitFileError` naming the file and line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")  # a BOM is not part of the first path
    except FileNotFoundError:
        raise MissingFileError(f"split file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"split file {path} cannot be read as text: {exc}") from exc
    n_fields = 4 if with_offsets else 1
    kind = "test (path + 3 offsets)" if with_offsets else "train (path only)"
    entries = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        where = f"{path}:{line_no}"
        if len(fields) != n_fields:
            raise SplitFileError(
                f"{where}: a {kind} list line needs {n_fields} field(s), "
                f"got {len(fields)}: {line!r}"
            )
        try:
            split_rel_path(fields[0])
        except ValueError as exc:
            raise SplitFileError(f"{where}: {exc}") from None
        offsets = None
        if with_offsets:
            try:
                values = tuple(float(f) for f in fields[1:])
            except ValueError:
                raise SplitFileError(f"{where}: offsets are not numbers: {line!r}") from None
            if not all(math.isfinite(v) and -1.0 <= v <= 1.0 for v in values):
                raise SplitFileError(f"{where}: offsets must be finite and in [-1, 1]: {line!r}")
            offsets = values
        entries.append(SplitEntry(fields[0], offsets, line_no))
    if not entries:
        raise SplitFileError(f"split file {path} lists no frames")
    return entries


def write_split_file(
    path: str | os.PathLike,
    entries: Iterable[str | tuple[str, Sequence[float]]],
) -> Path:
    """Write a split list: items are paths (train) or `(path, (ŝu, ŝv, θ̂))` (test). Returns path."""
    lines = []
    for entry in entries:
        if isinstance(entry, str):
            split_rel_path(entry)
            lines.append(entry)
        else:
            rel_path, offsets = entry
            split_rel_path(rel_path)
            if len(offsets) != 3:
                raise ValueError(f"{rel_path}: need 3 offsets, got {len(offsets)}")
            lines.append(" ".join([rel_path, *(_format_number(v) for v in offsets)]))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


# ------------------------------------------------------------------------------------------------
# oxts


def make_oxts_values(**fields: float) -> np.ndarray:
    """A (30,) float64 oxts record from named fields (names in OXTS_FIELDS); others are 0."""
    unknown = set(fields) - set(OXTS_FIELDS)
    if unknown:
        raise ValueError(f"unknown oxts fields {sorted(unknown)}; known: {OXTS_FIELDS}")
    values = np.zeros(len(OXTS_FIELDS), np.float64)
    for name, value in fields.items():
        values[OXTS_FIELDS.index(name)] = float(value)
    return values


def format_oxts(values: Sequence[float]) -> str:
    """One oxts line (30 space-separated numbers, round-trip exact), with a trailing newline."""
    values = np.asarray(values, np.float64)
    if values.shape != (len(OXTS_FIELDS),):
        raise ValueError(f"an oxts record has {len(OXTS_FIELDS)} values, got shape {values.shape}")
    return " ".join(_format_number(v) for v in values) + "\n"


def parse_oxts_text(text: str, source: str | os.PathLike) -> np.ndarray:
    """Parse an oxts file's text into (30,) float64; `source` names the file in errors."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if len(lines) != 1:
        raise CorruptFileError(
            f"oxts file {source}: expected one line of numbers, got {len(lines)}"
        )
    fields = lines[0].split()
    if len(fields) != len(OXTS_FIELDS):
        raise CorruptFileError(
            f"oxts file {source}: expected {len(OXTS_FIELDS)} numbers, got {len(fields)}"
        )
    try:
        values = np.array([float(f) for f in fields], np.float64)
    except ValueError:
        raise CorruptFileError(f"oxts file {source}: not all fields are numbers") from None
    for name, (lo, hi) in OXTS_VALID_RANGES.items():
        v = float(values[OXTS_FIELDS.index(name)])
        if not math.isfinite(v):
            raise CorruptFileError(f"oxts file {source}: field '{name}' is not finite ({v})")
        if not lo <= v <= hi:
            raise CorruptFileError(
                f"oxts file {source}: field '{name}' = {v!r} is outside its plausible range "
                f"[{lo:.6g}, {hi:.6g}] (OXTS_VALID_RANGES)"
            )
    return values


def read_oxts(path: str | os.PathLike) -> np.ndarray:
    """Read an oxts file -> (30,) float64 (field order OXTS_FIELDS)."""
    return parse_oxts_text(_read_text(path, "oxts file"), path)


# ------------------------------------------------------------------------------------------------
# calibration


def parse_calib_text(text: str, source: str | os.PathLike) -> dict[str, np.ndarray]:
    """Parse `calib_cam_to_cam.txt` text: `KEY: v v v` lines -> {KEY: float64 array}.

    Non-numeric entries (`calib_time`) are skipped. Malformed lines raise CorruptFileError.
    """
    calib = {}
    for line_no, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise CorruptFileError(f"calibration file {source}:{line_no}: no 'KEY:' in {line!r}")
        try:
            calib[key.strip()] = np.array([float(f) for f in rest.split()], np.float64)
        except ValueError:
            continue  # e.g. "calib_time: 09-Jan-2012 13:58:50"
    return calib


def read_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read `calib_cam_to_cam.txt` -> {key: float64 array}."""
    return parse_calib_text(_read_text(path, "calibration file"), path)


def calib_p_rect_02(calib: Mapping[str, np.ndarray], source: str | os.PathLike) -> np.ndarray:
    """The (3, 4) rectified projection matrix of the left colour camera (image_02)."""
    p = calib.get("P_rect_02")
    if p is None or p.shape != (12,):
        raise CorruptFileError(f"calibration file {source}: no 12-number P_rect_02 line")
    if not np.all(np.isfinite(p)):
        raise CorruptFileError(
            f"calibration file {source}: P_rect_02 has non-finite entries: {p.tolist()}"
        )
    p = p.reshape(3, 4)
    if not (p[0, 0] > 0 and p[1, 1] > 0):
        raise CorruptFileError(
            f"calibration file {source}: P_rect_02 focal lengths must be positive, "
            f"got fx={float(p[0, 0])!r}, fy={float(p[1, 1])!r}"
        )
    return p


def calib_s_rect_02(calib: Mapping[str, np.ndarray], source: str | os.PathLike) -> tuple[int, int]:
    """The rectified image size `(H, W)` that P_rect_02 refers to (S_rect_02 stores W H)."""
    s = calib.get("S_rect_02")
    if s is None or s.shape != (2,) or not np.all(s == np.round(s)) or np.any(s <= 0):
        raise CorruptFileError(f"calibration file {source}: no 'S_rect_02: W H' line")
    return int(s[1]), int(s[0])


def calib_text_with(calib_text: str, **entries: Sequence[float]) -> str:
    """`calib_text` with the lines `KEY: ...` of `entries` replaced (appended if absent)."""
    lines = calib_text.splitlines()
    for key, values in entries.items():
        new = f"{key}: " + " ".join(_format_calib_number(v) for v in values)
        for i, line in enumerate(lines):
            if line.partition(":")[0].strip() == key:
                lines[i] = new
                break
        else:
            lines.append(new)
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------
# images


def read_png_rgb(path: str | os.PathLike, what: str = "image") -> np.ndarray:
    """Read an image file -> (H, W, 3) uint8 RGB. Missing -> MissingFileError; undecodable
    (e.g. a truncated PNG) -> CorruptFileError; both name the file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MissingFileError(f"{what} {path} does not exist") from None
    except OSError as exc:
        raise CorruptFileError(f"{what} {path} cannot be read: {exc}") from exc
    if not data:
        raise CorruptFileError(f"{what} {path} cannot be decoded: the file is empty (0 bytes)")
    try:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as exc:
        raise CorruptFileError(f"{what} {path} cannot be decoded: {exc.err}") from exc
    if bgr is None:
        raise CorruptFileError(f"{what} {path} cannot be decoded (truncated or not an image)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_png_rgb(path: str | os.PathLike, rgb_u8: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 RGB array as a PNG (directories created)."""
    rgb_u8 = np.asarray(rgb_u8)
    if rgb_u8.dtype != np.uint8 or rgb_u8.ndim != 3 or rgb_u8.shape[2] != 3:
        raise ValueError(
            f"{path}: need an (H, W, 3) uint8 RGB array, got {rgb_u8.dtype} {rgb_u8.shape}"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb_u8, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"OpenCV could not encode {path} as PNG")
    path.write_bytes(png.tobytes())
    return path


# ------------------------------------------------------------------------------------------------
# writing a frame


def write_calib(root: str | os.PathLike, day: str, calib_text: str) -> Path:
    """Write `raw_data/<day>/calib_cam_to_cam.txt`; the text must contain P_rect_02."""
    path = Path(root) / "raw_data" / day / CALIB_FILE_NAME
    calib_p_rect_02(parse_calib_text(calib_text, "<calib_text>"), "<calib_text>")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(calib_text)
    return path


def write_frame(
    root: str | os.PathLike,
    rel_path: str,
    grd_rgb_u8: np.ndarray,
    sat_rgb_u8: np.ndarray,
    oxts_values: Sequence[float],
    calib_text: str | None = None,
) -> FramePaths:
    """Write one frame in the KITTI cross-view layout under `root`.

    Args:
      root: dataset root (the directory holding `raw_data/` and `satmap/`).
      rel_path: split-list path `<day>/<drive>/<frame>.png`.
      grd_rgb_u8: (H, W, 3) uint8 RGB left-camera image -> `image_02/data/<frame>.png`.
      sat_rgb_u8: (512, 512, 3) uint8 RGB north-up tile centred on the GPS fix -> `satmap/...`.
      oxts_values: 30 numbers in OXTS_FIELDS order (see :func:`make_oxts_values`); yaw in rad,
        0 = east, counter-clockwise positive.
      calib_text: if given, written to `raw_data/<day>/calib_cam_to_cam.txt` (one per day).
    Returns: the frame's :class:`FramePaths`.
    """
    paths = frame_paths(root, rel_path)
    if calib_text is not None:
        write_calib(root, paths.day, calib_text)
    write_png_rgb(paths.grd_png, grd_rgb_u8)
    write_png_rgb(paths.sat_png, sat_rgb_u8)
    paths.oxts_txt.parent.mkdir(parents=True, exist_ok=True)
    paths.oxts_txt.write_text(format_oxts(oxts_values))
    return paths


# ------------------------------------------------------------------------------------------------


def _read_text(path: str | os.PathLike, what: str) -> str:
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8-sig")  # UTF-8; a leading BOM is dropped
    except FileNotFoundError:
        raise MissingFileError(f"{what} {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CorruptFileError(f"{what} {path} cannot be read as text: {exc}") from exc


def _format_calib_number(value: float) -> str:
    """KITTI calibration style (`7.215377e+02`), falling back to round-trip text if inexact."""
    text = f"{float(value):e}"
    return text if float(text) == float(value) else repr(float(value))


def _format_number(value: float) -> str:
    """Shortest round-trip text of a float (integers without a decimal point)."""
    value = float(value)
    if value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return repr(value)
