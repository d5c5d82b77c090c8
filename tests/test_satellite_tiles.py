"""Tests of satellite-tile preparation from georeferenced orthophotos the synthetic world writes."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from hiacc_jax import mercator
from hiacc_jax.constants import KITTI_SAT_METERS_PER_PIXEL as MPP
from hiacc_jax.data import satellite_tiles as st
from hiacc_jax.data import synthetic as syn
from hiacc_jax.data.synthetic.town import TownConfig

TOWN = TownConfig(side_m=80.0, margin_m=56.0, road_spacing_m=(35.0, 50.0))
DAY, DRIVE = "2000_01_01", "2000_01_01_drive_0001_sync"


@pytest.fixture(scope="module")
def world():
    return syn.SyntheticWorld(21, TOWN)


@pytest.fixture(scope="module")
def frames(world):
    d = world.sample_drive(np.random.default_rng(0), 4)
    return d.gps_en_m[[0, 3]]  # two fixes along a road


def _kitti_tree(root: Path, world, gps_list, names=None) -> list[str]:
    rels = []
    for i, (e, n) in enumerate(gps_list):
        lat, lon = world.en_to_latlon(e, n)
        name = names[i] if names else f"{i:010d}"
        p = root / "raw_data" / DAY / DRIVE / "oxts" / "data" / f"{name}.txt"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(syn.oxts_line(float(lat), float(lon), 0.3, 8.0, 0.0, 0.0, 0.0))
        rels.append(f"{DAY}/{DRIVE}/{name}.png")
    return rels


def _read_rgb(p: Path) -> np.ndarray:
    return cv2.imread(str(p), cv2.IMREAD_COLOR)[..., ::-1]


def test_mercator_round_trip_and_tile_pixel():
    lat, lon = np.array([49.015, -33.9, 60.1]), np.array([8.43, 151.2, -10.0])
    x, y = mercator.latlon_to_mercator_m(lat, lon)
    la, lo = mercator.mercator_m_to_latlon(x, y)
    np.testing.assert_allclose(la, lat, atol=1e-11)
    np.testing.assert_allclose(lo, lon, atol=1e-11)
    # zoom 18, scale 2 web-map pixel, = 0.1958 ground m at 49.015 deg
    assert math.isclose(st.TILE_PIXEL_MERCATOR_M, 156543.03392 / 2**19, rel_tol=1e-12)
    # a local step of 1 ground metre north at the benchmark latitude is 1/cos(49.015) Mercator m
    x1, y1 = mercator.latlon_to_mercator_m(49.015 + 1e-5, 8.43)
    x0, y0 = mercator.latlon_to_mercator_m(49.015, 8.43)
    ground_m = 1e-5 * math.pi / 180 * 6378137.0
    assert math.isclose((y1 - y0) * st.MERCATOR_TO_GROUND_AT_BENCHMARK, ground_m, rel_tol=1e-4)


def test_bilinear_sample():
    img = np.arange(12, dtype=np.float32).reshape(3, 4)
    v, ok = st.bilinear_sample(
        img, np.array([0.0, 1.5, 2.0, -0.1]), np.array([0.0, 2.25, 3.0, 0.0])
    )
    np.testing.assert_allclose(v[:3], [0.0, 1.5 * 4 + 2.25, 11.0])
    assert ok.tolist() == [True, True, True, False] and v[3] == 0


def test_world_file_tiles_equal_direct_render(world, frames, tmp_path):
    img, g = world.orthophoto()
    ortho = tmp_path / "town.png"
    cv2.imwrite(str(ortho), img[..., ::-1])
    st.write_world_file(tmp_path / "town.pgw", g)
    root = tmp_path / "kitti"
    rels = _kitti_tree(root, world, frames)
    split = tmp_path / "list.txt"
    split.write_text(f"{rels[0]}\n{rels[1]} 0.1 -0.2 0.3\n")
    written = st.prepare_tiles(ortho, root, split)
    assert [p.relative_to(root).as_posix() for p in written] == [f"satmap/{r}" for r in rels]
    for rel, gps in zip(rels, frames, strict=True):
        cut = _read_rgb(root / "satmap" / rel).astype(int)
        direct = world.render_satellite(gps).astype(int)
        assert cut.shape == (512, 512, 3)
        diff = np.abs(cut - direct)
        assert diff.max() <= 1 and diff.mean() < 0.01, (diff.max(), diff.mean())
    # a wrong mapping would not match: a tile one metre off
    off = world.render_satellite(frames[0] + np.array([1.0, 0.0])).astype(int)
    assert np.abs(_read_rgb(root / "satmap" / rels[0]).astype(int) - off).mean() > 3


def test_geotiff_tiles_equal_direct_render(world, frames, tmp_path):
    img, g = world.orthophoto()
    tif = tmp_path / "town.tif"
    st.write_geotiff(tif, img, g)
    g2 = st.read_geotiff_georef(tif)
    for a, b in zip(
        (g.x0_m, g.y0_m, g.pixel_x_m, g.pixel_y_m),
        (g2.x0_m, g2.y0_m, g2.pixel_x_m, g2.pixel_y_m),
        strict=True,
    ):
        assert math.isclose(a, b, rel_tol=0, abs_tol=1e-6)
    root = tmp_path / "kitti"
    rels = _kitti_tree(root, world, frames)
    assert st.main([str(tif), "--kitti-root", str(root)]) == 0  # every oxts file, no split
    for rel, gps in zip(rels, frames, strict=True):
        diff = np.abs(_read_rgb(root / "satmap" / rel).astype(int) - world.render_satellite(gps))
        assert diff.max() <= 1 and diff.mean() < 0.01


@pytest.mark.parametrize("factor", [0.5, 1.6])
def test_other_resolution_is_resampled(world, frames, tmp_path, factor):
    """An orthophoto at another resolution (finer: area-averaged; coarser: interpolated)."""
    ortho_mpp = MPP * factor
    side = int(2 * (TOWN.side_m / 2 + 52.0) / ortho_mpp)
    img = world.render_satellite((0.0, 0.0), side_px=side, mpp=ortho_mpp)
    k = st.MERCATOR_TO_GROUND_AT_BENCHMARK
    x0, y0 = world._origin_merc
    half = (side - 1) / 2 * ortho_mpp
    g = st.Georef(
        x0_m=x0 - half / k, y0_m=y0 + half / k, pixel_x_m=ortho_mpp / k, pixel_y_m=ortho_mpp / k
    )
    cv2.imwrite(str(tmp_path / "o.jpg"), img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    st.write_world_file(tmp_path / "o.jgw", g)
    root = tmp_path / "kitti"
    rels = _kitti_tree(root, world, frames)
    st.prepare_tiles(tmp_path / "o.jpg", root)
    for rel, gps in zip(rels, frames, strict=True):
        cut = _read_rgb(root / "satmap" / rel).astype(float)
        direct = world.render_satellite(gps).astype(float)
        err = np.abs(cut - direct).mean()
        assert err < (2.5 if factor < 1 else 5.0), err  # measured 0.9-1.3 and 2.8-3.1
        # and clearly better than the same tile 2 m off (the check can fail)
        wrong = np.abs(cut - world.render_satellite(gps + np.array([0.0, 2.0]))).mean()
        assert wrong > 3 * err, (err, wrong)


def test_frame_outside_orthophoto_is_named(world, frames, tmp_path):
    img, g = world.orthophoto()
    cv2.imwrite(str(tmp_path / "t.png"), img[..., ::-1])
    st.write_world_file(tmp_path / "t.pgw", g)
    root = tmp_path / "kitti"
    far = np.array([frames[0], frames[0] + np.array([0.0, 500.0])])
    _kitti_tree(root, world, far, names=["0000000000", "0000000007"])
    with pytest.raises(
        ValueError, match=f"frame {DAY}/{DRIVE}/0000000007.png.*outside the orthophoto"
    ):
        st.prepare_tiles(tmp_path / "t.png", root)
    assert st.main([str(tmp_path / "t.png"), "--kitti-root", str(root)]) == 1


def test_bad_georeference_errors(tmp_path):
    img = np.zeros((8, 8, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    with pytest.raises(ValueError, match="no world file"):
        st.read_orthophoto(tmp_path / "a.png")
    (tmp_path / "a.pgw").write_text("0.3\n0.01\n0.0\n-0.3\n100\n200\n")
    with pytest.raises(ValueError, match="not a north-up"):
        st.read_orthophoto(tmp_path / "a.png")
    (tmp_path / "a.pgw").write_text("0.3\n0\n0\n")
    with pytest.raises(ValueError, match="expected 6 numbers"):
        st.read_orthophoto(tmp_path / "a.png")
    from PIL import Image, TiffImagePlugin

    ifd = TiffImagePlugin.ImageFileDirectory_v2()
    ifd[33550] = (1.0, 1.0, 0.0)
    ifd.tagtype[33550] = 12
    ifd[33922] = (0.0, 0.0, 0.0, 500000.0, 5400000.0, 0.0)
    ifd.tagtype[33922] = 12
    ifd[34735] = (1, 1, 0, 2, 1024, 0, 1, 1, 3072, 0, 1, 32632)  # UTM 32N
    ifd.tagtype[34735] = 3
    Image.fromarray(img).save(tmp_path / "utm.tif", tiffinfo=ifd)
    with pytest.raises(ValueError, match="EPSG:32632 is not Web Mercator"):
        st.read_orthophoto(tmp_path / "utm.tif")
    Image.fromarray(img).save(tmp_path / "plain.tif")
    with pytest.raises(ValueError, match="no georeference"):
        st.read_orthophoto(tmp_path / "plain.tif")
    with pytest.raises(FileNotFoundError, match="orthophoto not found"):
        st.read_orthophoto(tmp_path / "missing.png")


def test_pixel_is_point_geotiff(tmp_path):
    from PIL import Image, TiffImagePlugin

    ifd = TiffImagePlugin.ImageFileDirectory_v2()
    ifd[33550] = (0.5, 0.25, 0.0)
    ifd.tagtype[33550] = 12
    ifd[33922] = (0.0, 0.0, 0.0, 1000.0, 2000.0, 0.0)
    ifd.tagtype[33922] = 12
    ifd[34735] = (1, 1, 0, 2, 1025, 0, 1, 2, 3072, 0, 1, 3857)  # PixelIsPoint
    ifd.tagtype[34735] = 3
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp_path / "p.tif", tiffinfo=ifd)
    g = st.read_geotiff_georef(tmp_path / "p.tif")
    assert (g.x0_m, g.y0_m, g.pixel_x_m, g.pixel_y_m) == (1000.0, 2000.0, 0.5, 0.25)


def test_ground_scale_at_fix(world, frames, tmp_path):
    """At the benchmark latitude both scale modes agree; far from it they cut other ground."""
    img, g = world.orthophoto()
    cv2.imwrite(str(tmp_path / "t.png"), img[..., ::-1])
    st.write_world_file(tmp_path / "t.pgw", g)
    root = tmp_path / "kitti"
    rels = _kitti_tree(root, world, frames[:1])
    st.prepare_tiles(tmp_path / "t.png", root)
    a = _read_rgb(root / "satmap" / rels[0]).astype(int)
    assert (
        st.main([str(tmp_path / "t.png"), "--kitti-root", str(root), "--ground-scale-at-fix"]) == 0
    )
    b = _read_rgb(root / "satmap" / rels[0]).astype(int)
    # the town sits within metres of 49.015 deg: scales differ by < 1e-6, tiles (nearly) equal
    assert np.abs(a - b).max() <= 1
    # a town at 60 deg: the fixed Mercator pixel is 0.1958 * cos(60) / cos(49.015) ground metres
    far = syn.SyntheticWorld(21, TOWN, origin_latlon=(60.0, 10.0))
    img, g = far.orthophoto()
    cv2.imwrite(str(tmp_path / "f.png"), img[..., ::-1])
    st.write_world_file(tmp_path / "f.pgw", g)
    root2 = tmp_path / "kitti2"
    rels = _kitti_tree(root2, far, frames[:1])
    st.prepare_tiles(tmp_path / "f.png", root2, ground_scale_at_fix=True)
    c = _read_rgb(root2 / "satmap" / rels[0]).astype(int)
    # the world's metres are Mercator x cos(49.015): at 60 deg a true 0.1958 m pixel is
    # 0.1958 * cos(49.015) / cos(60) world metres
    world_mpp = MPP * math.cos(math.radians(49.015)) / math.cos(math.radians(60.0))
    direct = far.render_satellite(frames[0], mpp=world_mpp).astype(int)
    assert np.abs(c - direct).mean() < 3.0
    assert (
        np.abs(c - far.render_satellite(frames[0]).astype(int)).mean()
        > 3 * np.abs(c - direct).mean()
    )


def test_oxts_latlon_are_checked_as_the_reader_checks_them(tmp_path):
    p = tmp_path / "0000000000.txt"
    p.write_text(syn.oxts_line(float("nan"), 8.4, 0.3, 8.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"0000000000\.txt: field 'lat' is not finite"):
        st.read_oxts_latlon(p)
    p.write_text(syn.oxts_line(49.0, 8.4, 0.3, 8.0, 0.0, 0.0, 0.0))
    assert st.read_oxts_latlon(p) == (49.0, 8.4)
    with pytest.raises(FileNotFoundError, match="oxts file not found"):
        st.read_oxts_latlon(tmp_path / "missing.txt")
