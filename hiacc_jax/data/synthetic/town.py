"""Procedural 2.5-D town for the synthetic world: layout and rasters (numpy + opencv).

Frames and units: a local east/north frame in metres (E east, N north, origin at the town centre;
see `hiacc_jax.data.synthetic.world` for its mapping to lat/lon). The town is laid out in a rotated
"street frame" (a, b): ``E = a cos(phi) - b sin(phi)``, ``N = a sin(phi) + b cos(phi)``.

Rasters are north-up with square cells of ``mpp`` metres; the centre of cell (row i, col j) is at
``E = e0 + j·mpp``, ``N = n0 - i·mpp``. Heights are metres above the ground plane (height 0).

Layers (all (n, n) unless said):
  ground_albedo (n, n, 3) float32 in [0, 1]: the ground surface as the car sees it (roads, markings,
      sidewalks, grass, soil), i.e. the world with nothing above the ground;
  top_albedo (n, n, 3) float32: what a camera looking straight down sees on the satellite's day
      (roofs, car tops, tree canopies over the ground);
  obj_height float32: top of solid objects standing on the ground (buildings, car bodies, tree
      trunks, raised sidewalks); obj_type uint8 (see OBJ_*); obj_color (n, n, 3) float32: side
      (facade, body, bark, kerb) colour;
  sat_height float32: solid tops on the satellite's day (for its shadows; some parked cars differ);
  canopy_top, canopy_bottom float32: a floating tree-canopy band (0 where none).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from hiacc_jax.constants import KITTI_SAT_METERS_PER_PIXEL
from hiacc_jax.data.synthetic.noise import fbm

OBJ_NONE, OBJ_BUILDING, OBJ_CAR, OBJ_TRUNK, OBJ_KERB = 0, 1, 2, 3, 4
SIDEWALK_WIDTH_M = 2.5
SIDEWALK_HEIGHT_M = 0.12
LANE_WIDTH_M = 3.25
PARKING_WIDTH_M = 2.2


@dataclass(frozen=True)
class TownConfig:
    """Size and density of a town (metres unless said)."""

    side_m: float = 400.0  # side of the built square (roads, blocks); drives stay inside it
    margin_m: float = 60.0  # open ground around it (> half a 512-px tile, 50.1 m)
    mpp: float = KITTI_SAT_METERS_PER_PIXEL  # raster cell size
    road_spacing_m: tuple[float, float] = (55.0, 110.0)
    curved_road: bool = True
    tree_density: float = 1.0  # multiplier on street/park trees
    car_density: float = 1.0  # multiplier on parked cars
    # Longitudinal cues (off by default: the default world stays as it was). Their draws come
    # from a generator of their own, so switching them on changes nothing else in the town.
    street_poles: bool = False  # lamp / sign poles on the sidewalks at irregular gaps (9-35 m)
    tree_jitter: float = 0.0  # street-tree positions jittered by ±this fraction of their spacing


@dataclass
class Road:
    """A road: centreline (m, 2) in E/N metres (sampled densely), cross-section, markings."""

    centre_en: np.ndarray
    lanes_per_dir: int
    parking: bool
    straight: bool

    @property
    def half_width_m(self) -> float:
        return self.lanes_per_dir * LANE_WIDTH_M + (PARKING_WIDTH_M if self.parking else 0.0)


@dataclass
class Town:
    """A generated town: config, street-frame angle, roads, rasters (see the module docstring)."""

    config: TownConfig
    angle_rad: float
    e0: float
    n0: float
    mpp: float
    roads: list[Road]
    size_px: int
    layers: dict[str, np.ndarray] = field(default_factory=dict)

    def en_to_rc(self, e, n):
        """Fractional (row, col) of E/N metres."""
        return (self.n0 - np.asarray(n)) / self.mpp, (np.asarray(e) - self.e0) / self.mpp

    def street_coords(self, e, n):
        """(a, b) street-frame metres of E/N points."""
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        e = np.asarray(e)
        n = np.asarray(n)
        return e * c + n * s, -e * s + n * c


# ----------------------------------------------------------------------------------------------
# Drawing helpers (polygons in E/N metres -> raster)


class _Canvas:
    def __init__(self, town: Town):
        self.t = town
        self.n = town.size_px

    def poly_px(self, pts_en: np.ndarray) -> np.ndarray:
        r, c = self.t.en_to_rc(pts_en[:, 0], pts_en[:, 1])
        # Fixed point with 4 fractional bits; cv2 polygon coordinates are (x=col, y=row).
        return np.round(np.stack([c, r], axis=1) * 16).astype(np.int32)

    def mask(self, polys_en: list[np.ndarray]) -> np.ndarray:
        m = np.zeros((self.n, self.n), np.uint8)
        if polys_en:
            cv2.fillPoly(m, [self.poly_px(p) for p in polys_en], 1, lineType=cv2.LINE_8, shift=4)
        return m.astype(bool)

    def bbox_mask(self, poly_en: np.ndarray, pad_px: int = 2):
        """(row slice, col slice, local bool mask) of one polygon, for cheap local painting."""
        px = self.poly_px(poly_en)
        c0 = max(int(px[:, 0].min() // 16) - pad_px, 0)
        r0 = max(int(px[:, 1].min() // 16) - pad_px, 0)
        c1 = min(int(px[:, 0].max() // 16) + pad_px + 1, self.n)
        r1 = min(int(px[:, 1].max() // 16) + pad_px + 1, self.n)
        if c1 <= c0 or r1 <= r0:
            return None
        m = np.zeros((r1 - r0, c1 - c0), np.uint8)
        loc = px - np.array([c0 * 16, r0 * 16], np.int32)
        cv2.fillPoly(m, [loc], 1, lineType=cv2.LINE_8, shift=4)
        return slice(r0, r1), slice(c0, c1), m.astype(bool)

    def disk(self, e: float, n: float, radius_m: float):
        r, c = self.t.en_to_rc(e, n)
        rad = radius_m / self.t.mpp
        r0, r1 = max(int(r - rad) - 1, 0), min(int(r + rad) + 2, self.n)
        c0, c1 = max(int(c - rad) - 1, 0), min(int(c + rad) + 2, self.n)
        if r1 <= r0 or c1 <= c0:
            return None
        rr, cc = np.mgrid[r0:r1, c0:c1]
        d = np.hypot(rr - r, cc - c) / max(rad, 1e-6)
        return slice(r0, r1), slice(c0, c1), d


def _rect_ab(a0, a1, b0, b1) -> np.ndarray:
    return np.array([[a0, b0], [a1, b0], [a1, b1], [a0, b1]], np.float64)


def _strip(centre: np.ndarray, off_left: float, off_right: float) -> np.ndarray:
    """Polygon (E/N) of the band between signed offsets from a polyline (+ = left)."""
    d = np.gradient(centre, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    left = np.stack([-d[:, 1], d[:, 0]], axis=1)
    return np.concatenate([centre + off_left * left, (centre + off_right * left)[::-1]])


# ----------------------------------------------------------------------------------------------
# Town generation


def _positions(lo: float, hi: float, spacing, rng) -> list[float]:
    out = []
    x = lo + rng.uniform(0.15, 0.6) * spacing[0]
    while x < hi - 0.3 * spacing[0]:
        out.append(x)
        x += rng.uniform(*spacing)
    return out


def generate_town(seed: int, config: TownConfig = TownConfig()) -> Town:
    """Generate a town deterministically from `seed`. See the module docstring for the layers.

    One generator drives every layer, in this order (each layer's draws follow the previous
    layer's, so reordering them changes the town): the street frame, the road grid, the ground
    texture, the blocks' contents, the markings, the street trees and parked cars, the canopies.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7001]))
    cue_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7002]))
    cfg = config
    extent = cfg.side_m / 2 + cfg.margin_m
    n = int(math.ceil(2 * extent / cfg.mpp))
    half = (n - 1) / 2 * cfg.mpp
    angle = float(rng.uniform(-math.pi / 2, math.pi / 2))
    town = Town(config=cfg, angle_rad=angle, e0=-half, n0=half, mpp=cfg.mpp, roads=[], size_px=n)
    ab_to_en = _street_to_en(angle)
    grid = _lay_out_roads(rng, cfg, extent, ab_to_en)
    town.roads = grid.roads
    canvas = _Canvas(town)
    r = _ground_texture(rng, n, cfg.mpp)
    blocks = _fill_blocks(rng, cfg, grid, ab_to_en)
    _paint_open_areas(r, canvas, blocks.areas, cfg.mpp)
    walk, road_mask = _paint_roads(r, canvas, grid.roads)
    _paint_markings(rng, r, canvas, grid, road_mask, ab_to_en)
    _raise_kerbs(r, walk & ~road_mask)
    street_trees, parked_cars = _line_streets(rng, cfg, grid, ab_to_en, cue_rng)
    poles = _street_poles(cue_rng, cfg, grid) if cfg.street_poles else []
    r.sat_height = r.obj_height.copy()
    r.top = r.ground.copy()
    _raster_buildings(r, canvas, town, blocks.buildings, ~(walk | road_mask), ab_to_en)
    _raster_cars(r, canvas, blocks.cars + parked_cars)
    _raster_trees(rng, r, canvas, blocks.trees + street_trees, ab_to_en)
    _raster_poles(r, canvas, poles, ab_to_en)

    np.clip(r.ground, 0, 1, out=r.ground)
    np.clip(r.top, 0, 1, out=r.top)
    town.layers = dict(
        ground_albedo=r.ground,
        top_albedo=r.top,
        obj_height=r.obj_height,
        obj_type=r.obj_type,
        obj_color=np.clip(r.obj_color, 0, 1),
        sat_height=np.maximum(r.sat_height, r.canopy_top),
        canopy_top=r.canopy_top,
        canopy_bottom=r.canopy_bottom,
    )
    return town


def _street_to_en(angle: float):
    """The map (N, 2) street-frame (a, b) metres -> E/N metres of a town turned by `angle`."""
    ca, sa = math.cos(angle), math.sin(angle)

    def ab_to_en(pts):
        pts = np.asarray(pts, np.float64)
        return np.stack([pts[:, 0] * ca - pts[:, 1] * sa, pts[:, 0] * sa + pts[:, 1] * ca], 1)

    return ab_to_en


@dataclass
class _Grid:
    """The road network: ``roads`` = the roads at constant a (positions ``a_roads``, half-widths
    ``hw_a``), then those at constant b (``b_roads``, ``hw_b``), then the curved road if any
    (``curve_b`` = (mid b, amplitude, wavelength, phase) of its sine, else None). Street metres."""

    roads: list[Road]
    a_roads: list[float]
    b_roads: list[float]
    hw_a: list[float]
    hw_b: list[float]
    curve_b: tuple[float, float, float, float] | None
    lo: float  # the built square is [lo, hi]^2 in (a, b)
    hi: float


@dataclass
class _Blocks:
    """What fills the blocks between the roads (street-frame buildings and trees, E/N cars and
    areas). buildings: (poly_ab, height, roof rgb, facade rgb, pitched); trees: (a, b, radius,
    top, bottom); cars: (poly_en, colour, in_satellite, cabin poly_en); areas: (kind, poly_en, ...)
    with kind "park", "path", "field" (+ furrow angle), "lot" or "stall", painted in order."""

    buildings: list = field(default_factory=list)
    trees: list = field(default_factory=list)
    cars: list = field(default_factory=list)
    areas: list = field(default_factory=list)


@dataclass
class _Rasters:
    """The layers being painted (see the module docstring; top and sat_height are copies of the
    ground and of the solids made once the ground and kerbs are done)."""

    ground: np.ndarray
    meso: np.ndarray  # texture noise at 2-6 m, reused by later layers
    micro: np.ndarray  # per-cell noise
    obj_height: np.ndarray
    obj_type: np.ndarray
    obj_color: np.ndarray
    top: np.ndarray | None = None
    sat_height: np.ndarray | None = None
    canopy_top: np.ndarray | None = None
    canopy_bottom: np.ndarray | None = None


def _lay_out_roads(rng, cfg: TownConfig, extent: float, ab_to_en) -> _Grid:
    """Straight roads at random spacings along a and b, each with 1-2 lanes a way and maybe
    parking, plus a sine-shaped road between two b roads (``cfg.curved_road``)."""
    lo, hi = -cfg.side_m / 2, cfg.side_m / 2
    far = extent * 1.5
    a_roads = _positions(lo, hi, cfg.road_spacing_m, rng)  # roads at constant a (along b)
    b_roads = _positions(lo, hi, cfg.road_spacing_m, rng)  # roads at constant b (along a)
    if not a_roads or not b_roads:
        raise ValueError(
            f"town side {cfg.side_m} m too small for road spacing {cfg.road_spacing_m}"
        )
    roads = []
    s = np.arange(-far, far + 1e-9, 2.0)
    for a in a_roads:
        lanes = int(rng.choice([1, 1, 2]))
        roads.append(
            Road(
                ab_to_en(np.stack([np.full_like(s, a), s], 1)),
                lanes,
                bool(rng.random() < 0.7),
                True,
            )
        )
    for b in b_roads:
        lanes = int(rng.choice([1, 1, 2]))
        roads.append(
            Road(
                ab_to_en(np.stack([s, np.full_like(s, b)], 1)),
                lanes,
                bool(rng.random() < 0.7),
                True,
            )
        )
    curve_b = None
    if cfg.curved_road and len(b_roads) >= 2:
        k = int(rng.integers(0, len(b_roads) - 1))
        gap = b_roads[k + 1] - b_roads[k]
        amp = max(0.25 * gap - 8.0, 0.0)
        if amp > 3.0:
            wl = rng.uniform(120, 220)
            ph = rng.uniform(0, 2 * math.pi)
            mid = 0.5 * (b_roads[k] + b_roads[k + 1])
            ss = np.arange(-far, far + 1e-9, 1.0)
            bb = mid + amp * np.sin(2 * math.pi * ss / wl + ph)
            roads.append(Road(ab_to_en(np.stack([ss, bb], 1)), 1, False, False))
            curve_b = (mid, amp, wl, ph)
    hw_a = [roads[i].half_width_m for i in range(len(a_roads))]
    hw_b = [roads[len(a_roads) + i].half_width_m for i in range(len(b_roads))]
    return _Grid(roads, a_roads, b_roads, hw_a, hw_b, curve_b, lo, hi)


def _ground_texture(rng, n: int, mpp: float) -> _Rasters:
    """Open ground: a grass / soil mixture with texture at several scales; empty solids."""
    macro = fbm((n, n), rng, [120 / mpp, 30 / mpp], [1.0, 0.5])
    meso = fbm((n, n), rng, [6 / mpp, 2 / mpp], [0.6, 0.4])
    micro = rng.standard_normal((n, n)).astype(np.float32)
    grass = np.array([0.24, 0.36, 0.14], np.float32)
    soil = np.array([0.42, 0.36, 0.27], np.float32)
    mix = np.clip(0.5 + 0.35 * macro + 0.15 * meso, 0, 1)[..., None]
    ground = grass * (1 - mix) + soil * mix
    ground = ground * (1 + 0.12 * meso[..., None] + 0.05 * micro[..., None])
    return _Rasters(
        ground=ground.astype(np.float32),
        meso=meso,
        micro=micro,
        obj_height=np.zeros((n, n), np.float32),
        obj_type=np.zeros((n, n), np.uint8),
        obj_color=np.zeros((n, n, 3), np.float32),
    )


def _fill_blocks(rng, cfg: TownConfig, grid: _Grid, ab_to_en) -> _Blocks:
    """Each block between the grid roads (inside their sidewalks) becomes buildings (with
    courtyard trees), a park (trees, a sand path), a ploughed field or a parking lot (stalls,
    parked cars)."""
    lo, hi = grid.lo, grid.hi
    a_edges = [lo - 40.0, *grid.a_roads, hi + 40.0]
    b_edges = [lo - 40.0, *grid.b_roads, hi + 40.0]
    hw_a_e = [0.0, *grid.hw_a, 0.0]
    hw_b_e = [0.0, *grid.hw_b, 0.0]
    out = _Blocks()
    for i in range(len(a_edges) - 1):
        for j in range(len(b_edges) - 1):
            sw = SIDEWALK_WIDTH_M
            a0 = a_edges[i] + hw_a_e[i] + sw + 0.5
            a1 = a_edges[i + 1] - hw_a_e[i + 1] - sw - 0.5
            b0 = b_edges[j] + hw_b_e[j] + sw + 0.5
            b1 = b_edges[j + 1] - hw_b_e[j + 1] - sw - 0.5
            if a1 - a0 < 8 or b1 - b0 < 8:
                continue
            kind = rng.choice(["buildings", "park", "field", "lot"], p=[0.62, 0.16, 0.1, 0.12])
            if kind == "buildings":
                _block_buildings(rng, a0, a1, b0, b1, out.buildings, out.trees, cfg)
            elif kind == "park":
                out.areas.append(("park", ab_to_en(_rect_ab(a0, a1, b0, b1))))
                area = (a1 - a0) * (b1 - b0)
                for _ in range(int(area / 90 * cfg.tree_density)):
                    out.trees.append((rng.uniform(a0, a1), rng.uniform(b0, b1), *_tree_dims(rng)))
                # a sand path across the park
                pa = rng.uniform(a0, a1)
                out.areas.append(("path", ab_to_en(_rect_ab(pa - 1.2, pa + 1.2, b0, b1))))
            elif kind == "field":
                out.areas.append(
                    ("field", ab_to_en(_rect_ab(a0, a1, b0, b1)), rng.uniform(0, math.pi))
                )
            else:
                _parking_lot(rng, cfg, a0, a1, b0, b1, ab_to_en, out)
    return out


def _parking_lot(rng, cfg: TownConfig, a0, a1, b0, b1, ab_to_en, out: _Blocks) -> None:
    """A paved lot with rows of stall lines and cars in some stalls."""
    out.areas.append(("lot", ab_to_en(_rect_ab(a0, a1, b0, b1))))
    stall_w = 2.6
    for row_b in np.arange(b0 + 3.0, b1 - 2.5, 12.0):
        for a in np.arange(a0 + 1.5, a1 - 1.5, stall_w):
            out.areas.append(
                ("stall", ab_to_en(_rect_ab(a - 0.06, a + 0.06, row_b - 2.5, row_b + 2.5)))
            )
            if rng.random() < 0.55 * cfg.car_density and a + stall_w < a1 - 1.5:
                out.cars.append(
                    _car(rng, a + stall_w / 2, row_b, False, ab_to_en, rng.random() < 0.75)
                )


def _paint_open_areas(r: _Rasters, canvas: _Canvas, areas: list, mpp: float) -> None:
    """Parks' grass, their paths, ploughed fields, parking lots and their stall lines."""
    ground, micro = r.ground, r.micro
    for item in areas:
        sl = canvas.bbox_mask(item[1])
        if not sl:
            continue
        rs, cs, m = sl
        if item[0] == "park":
            ground[rs, cs][m] = ground[rs, cs][m] * 0.6 + np.array([0.2, 0.42, 0.12]) * 0.4
        elif item[0] == "lot":
            ground[rs, cs][m] = 0.3 + 0.02 * micro[rs, cs][m][:, None]
        elif item[0] == "stall":
            ground[rs, cs][m] = 0.8
        elif item[0] == "path":
            ground[rs, cs][m] = np.array([0.62, 0.55, 0.42], np.float32)
        elif item[0] == "field":
            rr, cc = np.nonzero(m)
            rr = (rr + rs.start) * mpp
            cc = (cc + cs.start) * mpp
            fur = 0.5 + 0.5 * np.sin(
                2 * math.pi * (cc * math.cos(item[2]) + rr * math.sin(item[2])) / 1.6
            )
            col = np.array([0.45, 0.37, 0.26], np.float32) * (0.8 + 0.3 * fur[:, None])
            ground[rs, cs][m] = col.astype(np.float32)


def _paint_roads(r: _Rasters, canvas: _Canvas, roads: list[Road]) -> tuple[np.ndarray, np.ndarray]:
    """Sidewalks along every road, then the carriageways' asphalt over them.

    Returns (sidewalk band incl. the carriageway, carriageway) bool (n, n) masks."""
    ground, meso, micro = r.ground, r.meso, r.micro
    walk_polys = []
    for rd in roads:
        hw = rd.half_width_m
        walk_polys.append(_strip(rd.centre_en, hw + SIDEWALK_WIDTH_M, -hw - SIDEWALK_WIDTH_M))
    walk = canvas.mask(walk_polys)
    sidewalk_col = np.array([0.56, 0.55, 0.52], np.float32)
    ground[walk] = sidewalk_col * (1 + 0.04 * micro[walk][:, None]) + 0.03 * meso[walk][:, None]
    road_mask = np.zeros(walk.shape, bool)
    for rd in roads:
        hw = rd.half_width_m
        road_mask |= canvas.mask([_strip(rd.centre_en, hw, -hw)])
    asphalt = (0.27 + 0.025 * meso + 0.015 * micro)[..., None] * np.array(
        [1.0, 1.0, 1.04], np.float32
    )
    ground[road_mask] = asphalt[road_mask]
    return walk, road_mask


def _paint_markings(
    rng, r: _Rasters, canvas: _Canvas, grid: _Grid, road_mask: np.ndarray, ab_to_en
) -> None:
    """Centre, lane and edge lines, cleared inside intersections, and zebra crossings on the arms
    of some intersections; only on the carriageway."""
    marks = []
    for rd in grid.roads:
        marks += _road_markings(rd, rng)
    mark_mask = canvas.mask(marks)
    crossings = _intersections(grid.roads, grid.a_roads, grid.b_roads, grid.curve_b, ab_to_en)
    inter_mask = np.zeros(road_mask.shape, bool)
    zebras = []
    for (ce, cn), r_clear, arms in crossings:
        sl = canvas.disk(ce, cn, r_clear)
        if sl is not None:
            rs, cs, d = sl
            inter_mask[rs, cs] |= d <= 1.0
        if rng.random() < 0.6:
            for dir_en, hw_arm, dist in arms:
                zebras += _zebra(np.array([ce, cn]), dir_en, hw_arm, dist)
    mark_mask &= ~inter_mask
    mark_mask |= canvas.mask(zebras)
    mark_mask &= road_mask
    r.ground[mark_mask] = np.array([0.86, 0.86, 0.84], np.float32) * (
        1 + 0.03 * r.micro[mark_mask][:, None]
    )


def _raise_kerbs(r: _Rasters, kerb: np.ndarray) -> None:
    """Sidewalks outside the carriageway are raised (kerb objects)."""
    r.obj_height[kerb] = SIDEWALK_HEIGHT_M
    r.obj_type[kerb] = OBJ_KERB
    r.obj_color[kerb] = np.array([0.62, 0.61, 0.58], np.float32)


def _line_streets(rng, cfg: TownConfig, grid: _Grid, ab_to_en, cue_rng=None) -> tuple[list, list]:
    """Street trees along the sidewalks' outer edge of some straight roads and cars in the
    parking strips, both kept away from the crossings. Returns (trees, cars) as in `_Blocks`.
    ``cfg.tree_jitter > 0`` moves each tree by a ``cue_rng`` draw (``rng``'s draws unchanged)."""
    trees, cars = [], []
    lo, hi = grid.lo, grid.hi
    a_roads, b_roads = grid.a_roads, grid.b_roads
    for idx, rd in enumerate(grid.roads):
        if not rd.straight:
            continue
        const_a = idx < len(a_roads)
        pos = a_roads[idx] if const_a else b_roads[idx - len(a_roads)]
        cross = b_roads if const_a else a_roads
        cross_hw = grid.hw_b if const_a else grid.hw_a
        hw = rd.half_width_m
        if rng.random() < 0.6:
            spacing = rng.uniform(8, 13) / max(cfg.tree_density, 1e-3)
            for side in (-1, 1):
                for t in np.arange(lo + rng.uniform(0, spacing), hi, spacing):
                    if cfg.tree_jitter > 0:
                        t = t + cue_rng.uniform(-cfg.tree_jitter, cfg.tree_jitter) * spacing
                    if min(abs(t - c) - h for c, h in zip(cross, cross_hw, strict=True)) < 10:
                        continue
                    off = side * (hw + SIDEWALK_WIDTH_M + 0.9)
                    ab = (pos + off, t) if const_a else (t, pos + off)
                    trees.append((*ab, *_tree_dims(rng)))
        if rd.parking:
            for side in (-1, 1):
                t = lo + rng.uniform(0, 6)
                while t < hi:
                    t += rng.uniform(5.2, 8.5)
                    if min(abs(t - c) - h for c, h in zip(cross, cross_hw, strict=True)) < 12:
                        continue
                    if rng.random() > 0.6 * cfg.car_density:
                        continue
                    off = side * (hw - PARKING_WIDTH_M / 2)
                    ab = (pos + off, t) if const_a else (t, pos + off)
                    cars.append(_car(rng, ab[0], ab[1], not const_a, ab_to_en, rng.random() < 0.75))
    return trees, cars


def _street_poles(rng, cfg: TownConfig, grid: _Grid) -> list:
    """Lamp and sign poles on both sidewalks of every straight road at irregular gaps
    (U(9, 35) m: no period a matcher could lock onto), off the crossings' clear areas.
    Returns [(a, b, height m, radius m, grey)] in the street frame."""
    poles = []
    for idx, rd in enumerate(grid.roads):
        if not rd.straight:
            continue
        const_a = idx < len(grid.a_roads)
        pos = grid.a_roads[idx] if const_a else grid.b_roads[idx - len(grid.a_roads)]
        cross = grid.b_roads if const_a else grid.a_roads
        cross_hw = grid.hw_b if const_a else grid.hw_a
        for side in (-1, 1):
            t = grid.lo + rng.uniform(0, 20)
            while t < grid.hi:
                if min(abs(t - c) - h for c, h in zip(cross, cross_hw, strict=True)) > 3:
                    off = side * (rd.half_width_m + 0.4)
                    ab = (pos + off, t) if const_a else (t, pos + off)
                    poles.append((*ab, rng.uniform(3.5, 8.0), rng.uniform(0.1, 0.18),
                                  rng.uniform(0.3, 0.6)))
                t += rng.uniform(9.0, 35.0)
    return poles


def _raster_poles(r: _Rasters, canvas: _Canvas, poles: list, ab_to_en) -> None:
    """Each pole: a thin solid column (type OBJ_TRUNK, grey) on the ground and on the satellite's
    day (its top a dark dot; the satellite render casts its shadow)."""
    for a, b, height, radius, grey in poles:
        e, nn = ab_to_en([[a, b]])[0]
        sl = canvas.disk(e, nn, radius)
        if sl is None:
            continue
        rs, cs, d = sl
        m = (d <= 1.0) & (r.obj_type[rs, cs] != OBJ_BUILDING)
        if not m.any():
            m = (d == d.min()) & (r.obj_type[rs, cs] != OBJ_BUILDING)
        col = np.array([grey, grey, grey * 1.05], np.float32)
        r.obj_height[rs, cs][m] = height
        r.obj_type[rs, cs][m] = OBJ_TRUNK
        r.obj_color[rs, cs][m] = col
        r.sat_height[rs, cs][m] = height
        r.top[rs, cs][m] = col * 0.6


def _raster_buildings(
    r: _Rasters, canvas: _Canvas, town: Town, buildings: list, buildable: np.ndarray, ab_to_en
) -> None:
    """Footprints (off the sidewalks and roads) as solids with facade colours; roofs on top,
    pitched ones as two halves lit differently."""
    mpp = town.mpp
    for poly_ab, height, roof, facade, pitched in buildings:
        poly = ab_to_en(poly_ab)
        sl = canvas.bbox_mask(poly)
        if sl is None:
            continue
        rs, cs, m = sl
        m = m & buildable[rs, cs]
        r.obj_height[rs, cs][m] = height
        r.sat_height[rs, cs][m] = height
        r.obj_type[rs, cs][m] = OBJ_BUILDING
        r.obj_color[rs, cs][m] = facade
        rr, cc = np.nonzero(m)
        roof_px = np.broadcast_to(roof, (rr.size, 3)).copy()
        if pitched:
            # two roof halves lit differently, split along the footprint's long axis
            e, nn = town.e0 + (cc + cs.start) * mpp, town.n0 - (rr + rs.start) * mpp
            pa, pb = town.street_coords(e, nn)
            (a0, b0), (a1, b1) = poly_ab.min(0), poly_ab.max(0)
            side = (pa > (a0 + a1) / 2) if (a1 - a0) < (b1 - b0) else (pb > (b0 + b1) / 2)
            roof_px *= np.where(side, 1.15, 0.8)[:, None]
        roof_px *= 1 + 0.05 * r.micro[rs, cs][m][:, None]
        r.top[rs, cs][m] = roof_px


def _raster_cars(r: _Rasters, canvas: _Canvas, cars: list) -> None:
    """Car bodies (1 m) with a cabin (1.45 m) on top; on the satellite's day only some."""
    for poly, col, in_sat, poly_cabin in cars:
        sl = canvas.bbox_mask(poly)
        if sl is None:
            continue
        rs, cs, m = sl
        r.obj_height[rs, cs][m] = 1.0
        r.obj_type[rs, cs][m] = OBJ_CAR
        r.obj_color[rs, cs][m] = col
        if in_sat:
            r.sat_height[rs, cs][m] = 1.0
            r.top[rs, cs][m] = col
        sl2 = canvas.bbox_mask(poly_cabin)
        if sl2 is None:
            continue
        rs, cs, m = sl2
        m = m & (r.obj_type[rs, cs] == OBJ_CAR)
        r.obj_height[rs, cs][m] = 1.45
        if in_sat:
            r.sat_height[rs, cs][m] = 1.45
            r.top[rs, cs][m] = r.top[rs, cs][m] * 0.55 + 0.05


def _raster_trees(rng, r: _Rasters, canvas: _Canvas, trees: list, ab_to_en) -> None:
    """Each tree: a lumpy canopy band (seen from above, shaded to its rim) and a solid trunk."""
    n = r.obj_height.shape[0]
    can_t = np.zeros((n, n), np.float32)
    can_b = np.zeros((n, n), np.float32)
    for a, b, radius, t_top, t_bot in trees:
        e, nn = ab_to_en([[a, b]])[0]
        sl = canvas.disk(e, nn, radius)
        if sl is None:
            continue
        rs, cs, d = sl
        # lumpy canopy outline
        m = d <= 1.0 - 0.12 * rng.random(d.shape).astype(np.float32) * (d > 0.7)
        can_t[rs, cs][m] = np.maximum(can_t[rs, cs][m], t_top - 1.0 * d[m] ** 2)
        can_b[rs, cs][m] = t_bot
        green = np.array([0.16, 0.3, 0.1], np.float32) * rng.uniform(0.75, 1.3, 3).astype(
            np.float32
        )
        shade = (1.15 - 0.45 * d[m] + 0.12 * r.micro[rs, cs][m])[:, None]
        r.top[rs, cs][m] = green * shade
        sl = canvas.disk(e, nn, 0.28)
        if sl is not None:
            rs, cs, d = sl
            m = (d <= 1.0) & (r.obj_type[rs, cs] != OBJ_BUILDING)
            if not m.any():
                m = d == d.min()
            r.obj_height[rs, cs][m] = t_bot + 0.5 * (t_top - t_bot)
            r.obj_type[rs, cs][m] = OBJ_TRUNK
            r.obj_color[rs, cs][m] = np.array([0.3, 0.22, 0.15], np.float32)
    # canopies never reach into buildings' interiors from above: keep the higher of the two
    inside = (r.obj_type == OBJ_BUILDING) & (can_t > 0) & (can_t <= r.obj_height)
    can_t[inside] = 0
    can_b[inside] = 0
    r.canopy_top, r.canopy_bottom = can_t, can_b


def _tree_dims(rng):
    radius = rng.uniform(1.8, 3.8)
    t_top = rng.uniform(6.0, 12.0)
    t_bot = rng.uniform(2.2, min(3.8, t_top - 2.5))
    return radius, t_top, t_bot


def _car(rng, a, b, along_a: bool, ab_to_en, in_sat: bool = True):
    half_l, half_w = 2.2, 0.9
    cab_l0, cab_l1 = -1.2, 0.9
    if along_a:
        body = _rect_ab(a - half_l, a + half_l, b - half_w, b + half_w)
        cab = _rect_ab(a + cab_l0, a + cab_l1, b - half_w + 0.1, b + half_w - 0.1)
    else:
        body = _rect_ab(a - half_w, a + half_w, b - half_l, b + half_l)
        cab = _rect_ab(a - half_w + 0.1, a + half_w - 0.1, b + cab_l0, b + cab_l1)
    palette = np.array(
        [
            [0.8, 0.8, 0.8],
            [0.1, 0.1, 0.12],
            [0.55, 0.05, 0.05],
            [0.15, 0.2, 0.45],
            [0.5, 0.5, 0.52],
            [0.85, 0.85, 0.9],
            [0.3, 0.35, 0.3],
        ],
        np.float32,
    )
    col = palette[rng.integers(len(palette))] * rng.uniform(0.9, 1.1)
    return ab_to_en(body), col.astype(np.float32), bool(in_sat), ab_to_en(cab)


def _block_buildings(rng, a0, a1, b0, b1, buildings, trees, cfg):
    roofs = np.array(
        [
            [0.55, 0.25, 0.18],
            [0.42, 0.42, 0.44],
            [0.22, 0.22, 0.25],
            [0.6, 0.58, 0.55],
            [0.35, 0.2, 0.15],
        ],
        np.float32,
    )
    facades = np.array(
        [
            [0.8, 0.75, 0.62],
            [0.9, 0.9, 0.88],
            [0.6, 0.6, 0.62],
            [0.62, 0.33, 0.25],
            [0.75, 0.68, 0.5],
        ],
        np.float32,
    )
    max_depth = max(min(15.0, (b1 - b0) / 2 - 1, (a1 - a0) / 2 - 1), 5.0)

    def add(rect):
        h = float(
            rng.choice(
                [rng.uniform(5, 10), rng.uniform(9, 18), rng.uniform(16, 26)], p=[0.5, 0.38, 0.12]
            )
        )
        roof = roofs[rng.integers(len(roofs))] * rng.uniform(0.9, 1.1)
        fac = facades[rng.integers(len(facades))] * rng.uniform(0.9, 1.1)
        buildings.append(
            (rect, h, roof.astype(np.float32), fac.astype(np.float32), bool(rng.random() < 0.6))
        )

    for side in range(4):
        along = (a0, a1) if side < 2 else (b0, b1)
        t = along[0] + rng.uniform(0, 4)
        while t < along[1] - 6:
            w = min(rng.uniform(8, 22), along[1] - t)
            d = rng.uniform(7, max_depth) if max_depth > 7 else max_depth
            sb = rng.uniform(0, 4)
            if rng.random() < 0.85:
                if side == 0:
                    add(_rect_ab(t, t + w, b0 + sb, b0 + sb + d))
                elif side == 1:
                    add(_rect_ab(t, t + w, b1 - sb - d, b1 - sb))
                elif side == 2:
                    add(_rect_ab(a0 + sb, a0 + sb + d, t, t + w))
                else:
                    add(_rect_ab(a1 - sb - d, a1 - sb, t, t + w))
            t += w + rng.choice([0.0, rng.uniform(2, 8)], p=[0.5, 0.5])
    # courtyard trees
    ia0, ia1, ib0, ib1 = (
        a0 + max_depth + 2,
        a1 - max_depth - 2,
        b0 + max_depth + 2,
        b1 - max_depth - 2,
    )
    if ia1 > ia0 and ib1 > ib0:
        for _ in range(int((ia1 - ia0) * (ib1 - ib0) / 150 * cfg.tree_density)):
            trees.append((rng.uniform(ia0, ia1), rng.uniform(ib0, ib1), *_tree_dims(rng)))


def _road_markings(rd: Road, rng) -> list[np.ndarray]:
    """Marking polygons (E/N) of one road: dashed/solid centre lines, lane lines, edge lines."""
    c = rd.centre_en
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    polys = []
    dash, gap = 3.0, 6.0
    phase = rng.uniform(0, dash + gap)

    def dashed(off, width):
        out = []
        start = phase
        while start < s[-1]:
            i0, i1 = np.searchsorted(s, [start, min(start + dash, s[-1])])
            if i1 > i0:
                out.append(_strip(c[i0 : i1 + 1], off + width / 2, off - width / 2))
            start += dash + gap
        return out

    if rd.lanes_per_dir == 1:
        polys += dashed(0.0, 0.15)
    else:
        polys.append(_strip(c, 0.25, 0.1))
        polys.append(_strip(c, -0.1, -0.25))
        polys += dashed(LANE_WIDTH_M, 0.15)
        polys += dashed(-LANE_WIDTH_M, 0.15)
    edge = rd.lanes_per_dir * LANE_WIDTH_M
    polys.append(_strip(c, edge, edge - 0.15))
    polys.append(_strip(c, -edge + 0.15, -edge))
    return polys


def _intersections(roads, a_roads, b_roads, curve_b, ab_to_en):
    """[(centre E/N, clearing radius, arms [(unit dir E/N, arm half-width, zebra distance)])]."""
    out = []
    na = len(a_roads)
    for i, a in enumerate(a_roads):
        for j, b in enumerate(b_roads):
            hwa, hwb = roads[i].half_width_m, roads[na + j].half_width_m
            ce = ab_to_en([[a, b]])[0]
            ua = ab_to_en([[1.0, 0.0]])[0]
            ub = ab_to_en([[0.0, 1.0]])[0]
            arms = [
                (ub, hwa, hwb + SIDEWALK_WIDTH_M + 1.0),
                (-ub, hwa, hwb + SIDEWALK_WIDTH_M + 1.0),
                (ua, hwb, hwa + SIDEWALK_WIDTH_M + 1.0),
                (-ua, hwb, hwa + SIDEWALK_WIDTH_M + 1.0),
            ]
            out.append((ce, math.hypot(hwa, hwb), arms))
    if curve_b is not None:
        mid, amp, wl, ph = curve_b
        for i, a in enumerate(a_roads):
            b = mid + amp * math.sin(2 * math.pi * a / wl + ph)
            ce = ab_to_en([[a, b]])[0]
            out.append((ce, roads[i].half_width_m + LANE_WIDTH_M + 1.5, []))
    return out


def _zebra(centre, dir_en, hw_arm, dist) -> list[np.ndarray]:
    """Zebra stripes across an arm leaving `centre` along `dir_en`, starting `dist` from it."""
    d = dir_en / np.linalg.norm(dir_en)
    lat = np.array([-d[1], d[0]])
    polys = []
    for x in np.arange(-hw_arm + 0.5, hw_arm - 0.4, 1.0):
        p0 = centre + dist * d + x * lat
        polys.append(np.array([p0, p0 + 0.5 * lat, p0 + 0.5 * lat + 3.0 * d, p0 + 3.0 * d]))
    return polys
