"""Satellite-tile preparation for one's own KITTI-layout recordings (issue 3, item 5).

From a north-up georeferenced orthophoto and KITTI oxts files, cut one 512x512 north-up RGB tile
per frame at the benchmark resolution, centred on the frame's GPS fix, into
``<kitti_root>/satmap/<day>/<drive>/<frame>.png`` (the layout the KITTI cross-view reader expects).

Georeferencing (decided here, used by the synthetic world too):

* The orthophoto's coordinates are **Web Mercator (EPSG:3857) metres** (:mod:`hiacc_jax.mercator`):
  ``x = R·lon``, ``y = R·ln(tan(pi/4 + lat/2))``, ``R = 6378137 m``, lon/lat in radians. This is the
  CRS of web-map imagery (the authors' tiles are Google zoom-18 tiles) and the one GIS tools export
  GeoTIFFs of such imagery in. Other CRSs (UTM, lat/lon degrees) are refused with an error:
  reproject first (e.g. ``gdalwarp -t_srs EPSG:3857``).
* A benchmark tile pixel is a zoom-18, scale-2 web-map pixel: ``156543.03392 / 2**19`` Mercator
  metres (0.29858 Mercator m/px), which is ``KITTI_SAT_METERS_PER_PIXEL`` = 0.195828508653 ground
  m/px at the benchmark latitude 49.015 deg (Mercator metres times ``cos(49.015 deg)``). As in the
  benchmark, the pixel size is fixed in Mercator units, i.e. the ground resolution is exactly the
  benchmark's at 49.015 deg and follows the Mercator scale elsewhere (``--ground-scale-at-fix``
  instead keeps 0.1958 ground m/px at each fix's own latitude).
* A tile is centred on the fix at its **geometric centre**: pixel centres are integer (row, col),
  the fix lies at ``((side-1)/2, (side-1)/2)`` = (255.5, 255.5) for 512 px, rows go south.
* Georeference sources: a world file beside the image (``.pgw/.jgw/.tfw/.wld``, or the generic
  ``<ext minus middle letter>w``; lines A, D, B, E, C, F with (C, F) the centre of the upper-left
  pixel; rotation terms must be 0), else GeoTIFF tags ModelPixelScale (33550) + ModelTiepoint
  (33922) or a north-up ModelTransformation (34264), honouring GTRasterTypeGeoKey
  (PixelIsArea / PixelIsPoint) and refusing a ProjectedCSTypeGeoKey other than 3857.
* Resampling: tile pixel centres are mapped to the orthophoto and sampled bilinearly; when the
  orthophoto is finer than the tile (more than 1 % smaller pixels), the needed window is first
  area-averaged (``cv2.INTER_AREA``) down to about the tile's resolution, so no aliasing.

CLI: ``python -m hiacc_jax.data.satellite_tiles ORTHO --kitti-root R [--split FILE]``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hiacc_jax.constants import (
    KITTI_SAT_LATITUDE_DEG,
    KITTI_SAT_METERS_PER_PIXEL,
    KITTI_SAT_SCALE,
    KITTI_SAT_SIDE_PX,
    KITTI_SAT_ZOOM,
)
from hiacc_jax.data.kitti_layout import OXTS_FIELDS, read_oxts
from hiacc_jax.mercator import ground_per_mercator_m, latlon_to_mercator_m, pixel_mercator_m

#: Ground metres per Web-Mercator metre at the benchmark latitude.
MERCATOR_TO_GROUND_AT_BENCHMARK = ground_per_mercator_m(KITTI_SAT_LATITUDE_DEG)
#: Size of a benchmark tile pixel in Web-Mercator metres (zoom 18, scale 2): 0.298582 m.
TILE_PIXEL_MERCATOR_M = pixel_mercator_m(KITTI_SAT_ZOOM, KITTI_SAT_SCALE)

_WEB_MERCATOR_EPSG = (3857, 3785, 900913, 102100, 102113)
_TAG_PIXEL_SCALE = 33550
_TAG_TIEPOINT = 33922
_TAG_TRANSFORMATION = 34264
_TAG_GEOKEYS = 34735
_GEOKEY_RASTER_TYPE = 1025
_GEOKEY_GEOGRAPHIC_TYPE = 2048
_GEOKEY_PROJECTED_TYPE = 3072
_RASTER_PIXEL_IS_POINT = 2


def bilinear_sample(image: np.ndarray, rows, cols, fill: float = 0.0):
    """Bilinear samples of `image` at fractional pixel positions (pixel centres are integers).

    Args:
      image: (H, W) or (H, W, C), any numeric dtype.
      rows, cols: float arrays of one shape S (row = down, col = right, in pixels).
      fill: value where a position is outside [0, H-1] x [0, W-1].
    Returns: (values float32 S + (C,) (or S for a 2-D image), valid bool S).
    """
    img = np.asarray(image)
    squeeze = img.ndim == 2
    if squeeze:
        img = img[..., None]
    h, w = img.shape[:2]
    r = np.asarray(rows, dtype=np.float64)
    c = np.asarray(cols, dtype=np.float64)
    valid = (r >= 0) & (r <= h - 1) & (c >= 0) & (c <= w - 1)
    r0 = np.clip(np.floor(r), 0, max(h - 2, 0)).astype(np.intp)
    c0 = np.clip(np.floor(c), 0, max(w - 2, 0)).astype(np.intp)
    r1 = np.minimum(r0 + 1, h - 1)
    c1 = np.minimum(c0 + 1, w - 1)
    fr = np.clip(r - r0, 0.0, 1.0)[..., None]
    fc = np.clip(c - c0, 0.0, 1.0)[..., None]
    top = img[r0, c0] * (1 - fc) + img[r0, c1] * fc
    bot = img[r1, c0] * (1 - fc) + img[r1, c1] * fc
    out = (top * (1 - fr) + bot * fr).astype(np.float32)
    out[~valid] = fill
    return (out[..., 0] if squeeze else out), valid


@dataclass(frozen=True)
class Georef:
    """North-up georeference: Mercator metres of pixel centres.

    The centre of pixel (row i, col j) is at ``x = x0_m + j·pixel_x_m``, ``y = y0_m - i·pixel_y_m``.
    """

    x0_m: float
    y0_m: float
    pixel_x_m: float
    pixel_y_m: float

    def pixel_of(self, x_m, y_m):
        """Fractional (row, col) of Mercator points."""
        return (self.y0_m - np.asarray(y_m)) / self.pixel_y_m, (
            np.asarray(x_m) - self.x0_m
        ) / self.pixel_x_m


@dataclass(frozen=True)
class Orthophoto:
    """An RGB orthophoto (H, W, 3) uint8 with its north-up Web-Mercator georeference."""

    image: np.ndarray
    georef: Georef
    path: str = "<memory>"


def world_file_path(image_path: str | os.PathLike) -> Path | None:
    """The existing world file of an image (.pgw/.jgw/.tfw/..., or .wld), or None."""
    p = Path(image_path)
    ext = p.suffix.lower().lstrip(".")
    cands = []
    if len(ext) >= 2:
        cands.append(ext[0] + ext[-1] + "w")
    cands += [ext + "w", "wld"]
    for c in cands:
        for variant in (c, c.upper()):
            q = p.with_suffix("." + variant)
            if q.is_file():
                return q
    return None


def read_world_file(path: str | os.PathLike) -> Georef:
    """Parse a six-line world file (A, D, B, E, C, F); only north-up (D = B = 0) is accepted."""
    try:
        vals = [float(t) for t in Path(path).read_text().split()]
    except ValueError as e:
        raise ValueError(f"world file {path}: non-numeric content ({e})") from None
    if len(vals) != 6:
        raise ValueError(f"world file {path}: expected 6 numbers, found {len(vals)}")
    a, d, b, e, c, f = vals
    if abs(d) > 1e-12 * abs(a) or abs(b) > 1e-12 * abs(a) or a <= 0 or e >= 0:
        raise ValueError(
            f"world file {path}: not a north-up georeference (A={a}, D={d}, B={b}, E={e}); "
            "rotated or flipped orthophotos are not supported"
        )
    return Georef(x0_m=c, y0_m=f, pixel_x_m=a, pixel_y_m=-e)


def write_world_file(path: str | os.PathLike, georef: Georef) -> None:
    """Write a north-up world file for `georef`."""
    g = georef
    Path(path).write_text(
        "\n".join(repr(float(v)) for v in (g.pixel_x_m, 0.0, 0.0, -g.pixel_y_m, g.x0_m, g.y0_m))
        + "\n"
    )


def _geokeys(tags) -> dict[int, int]:
    raw = tags.get(_TAG_GEOKEYS)
    if raw is None:
        return {}
    raw = [int(v) for v in raw]
    keys = {}
    for k in range(raw[3]):
        key_id, location, _count, value = raw[4 + 4 * k : 8 + 4 * k]
        if location == 0:
            keys[key_id] = value
    return keys


def read_geotiff_georef(path: str | os.PathLike) -> Georef:
    """Georeference of a GeoTIFF from its ModelPixelScale/ModelTiepoint (or ModelTransformation)."""
    from PIL import Image

    with Image.open(path) as im:
        tags = dict(im.tag_v2)
    keys = _geokeys(tags)
    epsg = keys.get(_GEOKEY_PROJECTED_TYPE)
    if epsg is not None and epsg not in _WEB_MERCATOR_EPSG:
        raise ValueError(
            f"GeoTIFF {path}: projected CRS EPSG:{epsg} is not Web Mercator (EPSG:3857); "
            "reproject it first (e.g. gdalwarp -t_srs EPSG:3857)"
        )
    if epsg is None and _GEOKEY_GEOGRAPHIC_TYPE in keys:
        raise ValueError(
            f"GeoTIFF {path}: geographic (lat/lon) CRS EPSG:{keys[_GEOKEY_GEOGRAPHIC_TYPE]}; "
            "only Web Mercator (EPSG:3857) is supported"
        )
    # PixelIsArea (default): raster (0, 0) is the upper-left corner of the upper-left pixel.
    half = 0.0 if keys.get(_GEOKEY_RASTER_TYPE) == _RASTER_PIXEL_IS_POINT else 0.5
    if _TAG_PIXEL_SCALE in tags and _TAG_TIEPOINT in tags:
        sx, sy = (float(v) for v in tags[_TAG_PIXEL_SCALE][:2])
        i, j, _k, x, y, _z = (float(v) for v in tags[_TAG_TIEPOINT][:6])
        if sx <= 0 or sy <= 0:
            raise ValueError(f"GeoTIFF {path}: non-positive ModelPixelScale ({sx}, {sy})")
        return Georef(
            x0_m=x + (half - i) * sx, y0_m=y - (half - j) * sy, pixel_x_m=sx, pixel_y_m=sy
        )
    if _TAG_TRANSFORMATION in tags:
        m = [float(v) for v in tags[_TAG_TRANSFORMATION]]
        if len(m) != 16 or abs(m[1]) > 1e-12 or abs(m[4]) > 1e-12 or m[0] <= 0 or m[5] >= 0:
            raise ValueError(f"GeoTIFF {path}: ModelTransformation is not north-up: {m}")
        return Georef(
            x0_m=m[3] + half * m[0], y0_m=m[7] + half * m[5], pixel_x_m=m[0], pixel_y_m=-m[5]
        )
    raise ValueError(
        f"{path}: no georeference: neither a world file (.pgw/.jgw/.tfw/.wld) beside it nor "
        "GeoTIFF ModelPixelScale+ModelTiepoint / ModelTransformation tags"
    )


def write_geotiff(path: str | os.PathLike, image: np.ndarray, georef: Georef) -> None:
    """Write an RGB uint8 (H, W, 3) image as a GeoTIFF tagged EPSG:3857, PixelIsArea."""
    from PIL import Image, TiffImagePlugin

    ifd = TiffImagePlugin.ImageFileDirectory_v2()
    g = georef
    ifd[_TAG_PIXEL_SCALE] = (float(g.pixel_x_m), float(g.pixel_y_m), 0.0)
    ifd.tagtype[_TAG_PIXEL_SCALE] = 12
    ifd[_TAG_TIEPOINT] = (
        0.0,
        0.0,
        0.0,
        g.x0_m - 0.5 * g.pixel_x_m,
        g.y0_m + 0.5 * g.pixel_y_m,
        0.0,
    )
    ifd.tagtype[_TAG_TIEPOINT] = 12
    # GTModelType=projected(1), GTRasterType=PixelIsArea(1), ProjectedCSType=3857.
    ifd[_TAG_GEOKEYS] = (1, 1, 0, 3, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, 3857)
    ifd.tagtype[_TAG_GEOKEYS] = 3
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(str(path), tiffinfo=ifd)


def read_orthophoto(path: str | os.PathLike) -> Orthophoto:
    """Load an orthophoto and its georeference (world file first, else GeoTIFF tags)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"orthophoto not found: {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"orthophoto {path}: cannot be decoded as an image")
    wf = world_file_path(path)
    if wf is not None:
        georef = read_world_file(wf)
    elif path.suffix.lower() in (".tif", ".tiff"):
        georef = read_geotiff_georef(path)
    else:
        raise ValueError(f"orthophoto {path}: no world file (.pgw/.jgw/.tfw/.wld) beside it")
    return Orthophoto(image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), georef=georef, path=str(path))


def cut_tile(
    ortho: Orthophoto,
    x_m: float,
    y_m: float,
    side_px: int = KITTI_SAT_SIDE_PX,
    tile_pixel_m: float = TILE_PIXEL_MERCATOR_M,
    frame: str = "",
) -> np.ndarray:
    """Cut a north-up tile centred on Mercator point (x_m, y_m).

    Args:
      ortho: the orthophoto.
      x_m, y_m: tile centre, Web-Mercator metres (lies at pixel ((side-1)/2, (side-1)/2)).
      side_px: tile side in pixels.
      tile_pixel_m: tile pixel size in Mercator metres (default: the benchmark's).
      frame: name used in error messages.
    Returns: (side_px, side_px, 3) uint8 RGB.
    Raises: ValueError naming `frame` if the tile is not entirely inside the orthophoto.
    """
    g = ortho.georef
    h, w = ortho.image.shape[:2]
    half = (side_px - 1) / 2.0
    offs = (np.arange(side_px, dtype=np.float64) - half) * tile_pixel_m
    xs = x_m + offs
    ys = y_m - offs
    # Extent check in the orthophoto's pixel frame (tile pixel centres must be samplable).
    r_lo, c_lo = g.pixel_of(xs[0], ys[0])
    r_hi, c_hi = g.pixel_of(xs[-1], ys[-1])
    if r_lo < 0 or c_lo < 0 or r_hi > h - 1 or c_hi > w - 1:
        raise ValueError(
            f"frame {frame or '(unnamed)'}: its {side_px}-px tile centred at Mercator "
            f"({x_m:.2f}, {y_m:.2f}) m spans orthophoto rows {r_lo:.1f}..{r_hi:.1f}, cols "
            f"{c_lo:.1f}..{c_hi:.1f}, outside the orthophoto {ortho.path} ({h} x {w} px)"
        )
    scale_x = tile_pixel_m / g.pixel_x_m
    scale_y = tile_pixel_m / g.pixel_y_m
    img = ortho.image
    r0 = c0 = 0
    sx = sy = 1.0
    if scale_x > 1.01 or scale_y > 1.01:
        # Area-average the needed window down to about the tile resolution first.
        r0 = max(int(math.floor(r_lo)) - 2, 0)
        c0 = max(int(math.floor(c_lo)) - 2, 0)
        r1 = min(int(math.ceil(r_hi)) + 3, h)
        c1 = min(int(math.ceil(c_hi)) + 3, w)
        win = img[r0:r1, c0:c1]
        out_w = max(int(round((c1 - c0) / max(scale_x, 1.0))), 2)
        out_h = max(int(round((r1 - r0) / max(scale_y, 1.0))), 2)
        img = cv2.resize(win, (out_w, out_h), interpolation=cv2.INTER_AREA)
        sx = (c1 - c0) / out_w
        sy = (r1 - r0) / out_h
    rows, cols = g.pixel_of(xs[None, :], ys[:, None])
    rows = np.broadcast_to(rows, (side_px, side_px))
    cols = np.broadcast_to(cols, (side_px, side_px))
    # Pixel k of the area-resized window covers [k·s, (k+1)·s) of the window: centre (k+.5)s-.5.
    vals, _ = bilinear_sample(img, (rows - r0 + 0.5) / sy - 0.5, (cols - c0 + 0.5) / sx - 0.5)
    return np.clip(np.rint(vals), 0, 255).astype(np.uint8)


def cut_aligned_tile(
    ortho: Orthophoto,
    x_m: float,
    y_m: float,
    heading_rad: float,
    side_px: int = KITTI_SAT_SIDE_PX,
    tile_pixel_m: float = TILE_PIXEL_MERCATOR_M,
) -> tuple[np.ndarray, np.ndarray]:
    """Cut a tile centred on Mercator point (x_m, y_m) and rotated so that ``heading_rad`` points
    along +u: the aligned tile of the KITTI reader (:func:`hiacc_jax.data.kitti.align_satellite`)
    for a prior camera at that point with that heading, sampled straight from the orthophoto.

    Tile pixel (u, v) (pixel-centre integers, centre ``c = (side-1)/2``) shows the Mercator point
    ``p + (u - c)·m·f + (v - c)·m·r`` with ``m = tile_pixel_m``, ``f = (cos h, sin h)`` (forward,
    +u) and ``r = (sin h, -cos h)`` (the heading's right, +v); heading 0 = east, CCW positive
    (oxts yaw). Bilinear, in one interpolation; no anti-aliasing, so ``tile_pixel_m`` should be
    about the orthophoto's pixel (resize the result, as the readers' inputs are resized).

    Returns: ``(tile (side, side, 3) float32 in [0, 1], valid (side, side) bool)``; pixels whose
    point lies outside the orthophoto are 0 and not valid (the reader's black corners).
    """
    if side_px < 2 or not (math.isfinite(tile_pixel_m) and tile_pixel_m > 0):
        raise ValueError(f"need side_px >= 2 and tile_pixel_m > 0, got {side_px}, {tile_pixel_m}")
    if not all(math.isfinite(float(v)) for v in (x_m, y_m, heading_rad)):
        raise ValueError(f"tile centre/heading must be finite, got {x_m}, {y_m}, {heading_rad}")
    half = (side_px - 1) / 2.0
    d = (np.arange(side_px, dtype=np.float64) - half) * tile_pixel_m
    du, dv = d[None, :], d[:, None]
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    xs = x_m + du * c + dv * s
    ys = y_m + du * s - dv * c
    rows, cols = ortho.georef.pixel_of(xs, ys)
    vals, valid = bilinear_sample(ortho.image, rows, cols)
    return vals / np.float32(255.0), valid


def frame_tile_orthophoto(
    tile_rgb_u8: np.ndarray, lat_deg: float, lon_deg: float, path: str = "<memory>"
) -> Orthophoto:
    """A benchmark frame's north-up tile (A, A, 3) uint8 (centred on its GPS fix at the geometric
    centre, :data:`TILE_PIXEL_MERCATOR_M` per pixel) as a small orthophoto, so that
    :func:`cut_aligned_tile` can cut a rotated window of it around another pose (KITTI, where no
    larger map exists). Scaled like :func:`cut_tile` at the benchmark latitude."""
    img = np.asarray(tile_rgb_u8)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"{path}: need an (A, A, 3) uint8 tile, got {img.dtype} {img.shape}")
    x, y = latlon_to_mercator_m(lat_deg, lon_deg)
    half_r, half_c = (img.shape[0] - 1) / 2.0, (img.shape[1] - 1) / 2.0
    m = TILE_PIXEL_MERCATOR_M
    g = Georef(x0_m=float(x) - half_c * m, y0_m=float(y) + half_r * m, pixel_x_m=m, pixel_y_m=m)
    return Orthophoto(image=img, georef=g, path=path)


def read_oxts_latlon(path: str | os.PathLike) -> tuple[float, float]:
    """(lat_deg, lon_deg) of a KITTI oxts file, read and checked as the KITTI reader reads it
    (:func:`~hiacc_jax.data.kitti_layout.read_oxts`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"oxts file not found: {path}")
    values = read_oxts(path)
    return float(values[OXTS_FIELDS.index("lat")]), float(values[OXTS_FIELDS.index("lon")])


def _frames_from_split(split_file: Path) -> list[str]:
    frames = []
    for n, line in enumerate(split_file.read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) not in (1, 4):
            raise ValueError(f"{split_file}:{n}: expected 1 or 4 fields, found {len(parts)}")
        frames.append(parts[0])
    return frames


def _frames_from_tree(kitti_root: Path) -> list[str]:
    frames = []
    for oxts in sorted((kitti_root / "raw_data").glob("*/*/oxts/data/*.txt")):
        drive_dir = oxts.parents[2]
        frames.append(f"{drive_dir.parent.name}/{drive_dir.name}/{oxts.stem}.png")
    if not frames:
        raise FileNotFoundError(
            f"no oxts files under {kitti_root}/raw_data/<day>/<drive>/oxts/data/"
        )
    return frames


def prepare_tiles(
    ortho: Orthophoto | str | os.PathLike,
    kitti_root: str | os.PathLike,
    split_file: str | os.PathLike | None = None,
    side_px: int = KITTI_SAT_SIDE_PX,
    tile_pixel_m: float = TILE_PIXEL_MERCATOR_M,
    ground_scale_at_fix: bool = False,
) -> list[Path]:
    """Cut `satmap/<day>/<drive>/<frame>.png` for every frame of the split (or every oxts file).

    Args:
      ortho: an `Orthophoto` or the path of one.
      kitti_root: the KITTI root holding ``raw_data/``; tiles go to ``<kitti_root>/satmap/``.
      split_file: optional list (1 or 4 fields a line: relative image path first).
      tile_pixel_m: tile pixel in Mercator metres (default: the benchmark's zoom-18 pixel).
      ground_scale_at_fix: instead make every tile exactly ``KITTI_SAT_METERS_PER_PIXEL`` ground
        metres per pixel at its own fix's latitude (Mercator pixel = mpp / cos(lat)); for
        recordings far from 49.015 deg whose tiles should keep the benchmark's ground resolution.
    Returns: the written tile paths. Raises naming the frame when its tile leaves the orthophoto.
    """
    if not isinstance(ortho, Orthophoto):
        ortho = read_orthophoto(ortho)
    root = Path(kitti_root)
    frames = _frames_from_split(Path(split_file)) if split_file else _frames_from_tree(root)
    written = []
    for rel in frames:
        day, drive, name = rel.split("/")[-3:]
        oxts = root / "raw_data" / day / drive / "oxts" / "data" / (Path(name).stem + ".txt")
        lat, lon = read_oxts_latlon(oxts)
        x, y = latlon_to_mercator_m(lat, lon)
        pix = (
            KITTI_SAT_METERS_PER_PIXEL / ground_per_mercator_m(lat)
            if ground_scale_at_fix
            else tile_pixel_m
        )
        tile = cut_tile(ortho, float(x), float(y), side_px, pix, frame=rel)
        out = root / "satmap" / day / drive / (Path(name).stem + ".png")
        out.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(out), cv2.cvtColor(tile, cv2.COLOR_RGB2BGR)):
            raise OSError(f"cannot write {out}")
        written.append(out)
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m hiacc_jax.data.satellite_tiles",
        description="Cut 512x512 benchmark satellite tiles from a Web-Mercator orthophoto.",
    )
    ap.add_argument("ortho", help="orthophoto: GeoTIFF, or any image with a world file beside it")
    ap.add_argument("--kitti-root", required=True, help="KITTI root holding raw_data/")
    ap.add_argument("--split", default=None, help="split list; default: every oxts file")
    ap.add_argument("--side", type=int, default=KITTI_SAT_SIDE_PX, help="tile side (px)")
    ap.add_argument(
        "--ground-scale-at-fix",
        action="store_true",
        help="0.1958 ground m/px at each fix's latitude instead of the fixed zoom-18 pixel",
    )
    args = ap.parse_args(argv)
    try:
        written = prepare_tiles(
            args.ortho,
            args.kitti_root,
            args.split,
            args.side,
            ground_scale_at_fix=args.ground_scale_at_fix,
        )
    except (ValueError, FileNotFoundError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {len(written)} tiles under {Path(args.kitti_root) / 'satmap'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
