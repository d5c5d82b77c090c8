"""Tests of hiacc_jax.models.unet: parity with the reference dump, shapes, norms, variants."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import parity_dir

from hiacc_jax.config import UNetConfig
from hiacc_jax.models.unet import (
    IMAGENET_MEAN_RGB,
    IMAGENET_STD_RGB,
    FeatureExtractor,
    UNet,
    count_conv_flops,
    init_feature_extractor,
    max_pool_2x2,
    nearest_indices,
    resize_nearest,
)

PARITY_DIR = parity_dir()  # the one resolved form (tests/conftest.py)


def _apply(cfg, variables, sat, grd):
    return jax.jit(FeatureExtractor(cfg).apply)(variables, sat, grd)


def _images(key, shape):
    return jax.random.uniform(jax.random.key(key), shape, jnp.float32)


# Parity --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def parity_data():
    weights, dump = PARITY_DIR / "peer_weights.npz", PARITY_DIR / "peer_dump.npz"
    if not (weights.is_file() and dump.is_file()):
        pytest.skip(f"parity data not found in {PARITY_DIR} (set HIACC_PARITY_DIR)")
    with np.load(dump) as d:
        data = {k: d[k] for k in d.files if k.startswith(("inputs/sat", "inputs/grd", "features/"))}
    return weights, data


@pytest.mark.parametrize("layout", ["NHWC", "NCHW"])
def test_reference_variant_matches_dump(parity_data, layout):
    from hiacc_jax.models.weights import import_reference_weights

    weights, d = parity_data
    cfg = UNetConfig.reference(layout=layout)
    imported = import_reference_weights(weights, cfg)
    sat = jnp.asarray(d["inputs/sat"].transpose(0, 2, 3, 1))
    grd = jnp.asarray(d["inputs/grd"].transpose(0, 2, 3, 1))
    out = dict(zip(("sat", "grd"), _apply(cfg, {"params": imported.params}, sat, grd), strict=True))
    for branch, pyr in out.items():
        for k, level in enumerate(cfg.levels):
            for kind, got in (("feat", pyr.feats[k]), ("conf", pyr.confs[k])):
                want = d[f"features/{branch}_{kind}_level{level}"].transpose(0, 2, 3, 1)
                assert got.shape == want.shape, (branch, kind, level)
                rel = np.abs(np.asarray(got) - want).max() / np.abs(want).max()
                assert rel <= 1e-4, f"{branch} {kind} level {level}: relative error {rel:.2e}"


# Shapes, norms, batch independence -------------------------------------------------------------


@pytest.mark.parametrize(
    "cfg,sat_hw,grd_hw",
    [
        (UNetConfig.compact(), (64, 64), (32, 128)),
        (UNetConfig.compact(variant="reference"), (37, 45), (27, 83)),  # odd sizes
        (UNetConfig.compact(levels=(0, 1, 2, 3)), (41, 40), (19, 66)),
        (UNetConfig.compact(divisor=4, levels=(0, 2)), (32, 48), (24, 56)),
    ],
)
def test_shapes_strides_channels_and_unit_norm(cfg, sat_hw, grd_hw):
    variables = init_feature_extractor(cfg, jax.random.key(0))
    sat, grd = _images(1, (2, *sat_hw, 3)), _images(2, (2, *grd_hw, 3))
    for pyr, hw in zip(_apply(cfg, variables, sat, grd), (sat_hw, grd_hw), strict=True):
        assert len(pyr.feats) == len(pyr.confs) == len(cfg.levels)
        for k, level in enumerate(cfg.levels):
            s = UNetConfig.level_stride(level)
            h, w = hw
            for _ in range(3 - level):
                h, w = h // 2, w // 2
            assert (h, w) == UNetConfig.level_hw(level, hw)
            assert h == hw[0] // s and w == hw[1] // s
            assert pyr.feats[k].shape == (2, h, w, cfg.level_channels(level))
            assert pyr.confs[k].shape == (2, h, w, 1)
            norms = np.sqrt(np.sum(np.square(np.asarray(pyr.feats[k])), axis=(1, 2, 3)))
            np.testing.assert_allclose(norms, 1.0, rtol=1e-5)
            assert np.all(np.isfinite(np.asarray(pyr.confs[k])))


def test_full_width_channels_and_params():
    cfg = UNetConfig.default()
    assert [cfg.level_channels(lv) for lv in cfg.levels] == [256, 128, 64]
    assert [UNetConfig.level_stride(lv) for lv in cfg.levels] == [8, 4, 2]
    from hiacc_jax.models.weights import expected_param_shapes

    shapes = expected_param_shapes(cfg)
    n = sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes))
    # The reference's 5 036 835 parameters minus damping (3) and, per branch, dec3 and conf3
    # (128*32*9 + 32*16*9 + 16*9 = 41 616), which levels 0..2 do not use.
    assert n == 5_036_835 - 3 - 2 * 41_616
    assert "conv_dec3_1" not in shapes["sat_net"] and "conf3" not in shapes["sat_net"]
    full = expected_param_shapes(UNetConfig.default(levels=(0, 1, 2, 3)))
    assert sum(int(np.prod(s.shape)) for s in jax.tree.leaves(full)) == 5_036_835 - 3
    only0 = expected_param_shapes(UNetConfig.default(levels=(0,)))
    assert not any(m.startswith("conv_dec") for m in only0["grd_net"])


def test_batch_independence():
    cfg = UNetConfig.compact(divisor=4)
    params = {"params": init_feature_extractor(cfg, jax.random.key(3))["params"]["grd_net"]}
    apply = jax.jit(UNet(cfg).apply)
    x = _images(4, (3, 24, 72, 3))
    full = apply(params, x)
    # Replace samples 0 and 2 by other images: sample 1 must not change.
    changed = apply(params, x.at[0].set(_images(7, (24, 72, 3))).at[2].set(1.0))
    single = apply(params, x[1:2])
    for a, b, c in zip(
        jax.tree.leaves(full), jax.tree.leaves(changed), jax.tree.leaves(single), strict=True
    ):
        np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(np.asarray(a[1]), np.asarray(c[0]), rtol=1e-5, atol=1e-7)
    assert not np.allclose(np.asarray(full.feats[0][0]), np.asarray(changed.feats[0][0]))


def test_layouts_agree():
    base = UNetConfig.compact(divisor=4, levels=(0, 1, 2, 3))
    variables = init_feature_extractor(base, jax.random.key(8))
    sat, grd = _images(9, (1, 36, 44, 3)), _images(10, (1, 21, 70, 3))
    a = _apply(base, variables, sat, grd)
    b = _apply(
        UNetConfig.compact(divisor=4, levels=(0, 1, 2, 3), layout="NCHW"), variables, sat, grd
    )
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)


def test_default_vs_reference_differences():
    """default(x) = reference((x - mean) / std) but relu at level 0 and single-sigmoid confs."""
    ref_cfg = UNetConfig.compact(divisor=4, variant="reference")
    def_cfg = UNetConfig.compact(divisor=4, variant="default")
    variables = init_feature_extractor(ref_cfg, jax.random.key(11))
    x = _images(12, (2, 32, 48, 3))
    x_norm = (x - jnp.asarray(IMAGENET_MEAN_RGB)) / jnp.asarray(IMAGENET_STD_RGB)
    model = UNet(ref_cfg)
    sub = {"params": variables["params"]["sat_net"]}
    ref = jax.jit(model.apply)(sub, x_norm)
    new = jax.jit(UNet(def_cfg).apply)(sub, x)
    # Level 0: relu before the pool; relu commutes with max-pool and the norm is global.
    r0 = np.maximum(np.asarray(ref.feats[0]), 0.0)
    r0 = r0 / np.sqrt(np.sum(r0**2, axis=(1, 2, 3), keepdims=True))
    np.testing.assert_allclose(np.asarray(new.feats[0]), r0, rtol=1e-4, atol=1e-6)
    assert np.any(np.asarray(ref.feats[0]) < 0) and np.all(np.asarray(new.feats[0]) >= 0)
    # Levels 1, 2: identical (the decoder starts with a relu).
    for k in (1, 2):
        np.testing.assert_allclose(
            np.asarray(new.feats[k]), np.asarray(ref.feats[k]), rtol=1e-4, atol=1e-6
        )
    # Confidence: reference c = sigmoid(-s), default = s, so s = -logit(c).
    for k in range(3):
        c = np.asarray(ref.confs[k], np.float64)
        assert c.min() > 0.2689 and c.max() < 0.5
        np.testing.assert_allclose(
            np.asarray(new.confs[k]), -np.log(c / (1 - c)), rtol=1e-4, atol=1e-5
        )


# Primitives -----------------------------------------------------------------------------------


def test_nearest_indices_golden_and_torch():
    np.testing.assert_array_equal(nearest_indices(2, 5), [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(nearest_indices(3, 6), [0, 0, 1, 1, 2, 2])
    np.testing.assert_array_equal(nearest_indices(4, 4), [0, 1, 2, 3])
    np.testing.assert_array_equal(nearest_indices(3, 7), [0, 0, 0, 1, 1, 2, 2])
    torch = pytest.importorskip("torch")
    for n_in, n_out in [(2, 5), (3, 7), (5, 11), (16, 33), (64, 129), (31, 63), (7, 15)]:
        src = torch.arange(n_in, dtype=torch.float32).reshape(1, 1, 1, n_in)
        want = torch.nn.functional.interpolate(src, size=(1, n_out), mode="nearest")
        np.testing.assert_array_equal(nearest_indices(n_in, n_out), want.numpy().ravel())


def test_resize_nearest_both_layouts():
    x = jnp.arange(2 * 3 * 5, dtype=jnp.float32).reshape(1, 3, 5, 2)  # NHWC, H=3, W=5
    y = resize_nearest(x, (7, 10), "NHWC")
    want = np.asarray(x)[:, nearest_indices(3, 7)][:, :, nearest_indices(5, 10)]
    np.testing.assert_array_equal(np.asarray(y), want)
    y2 = resize_nearest(jnp.transpose(x, (0, 3, 1, 2)), (7, 10), "NCHW")
    np.testing.assert_array_equal(np.asarray(y2).transpose(0, 2, 3, 1), want)


def _reduce_window_pool(x, layout):
    window = (1, 2, 2, 1) if layout == "NHWC" else (1, 1, 2, 2)
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, window, window, "VALID")


@pytest.mark.parametrize("layout", ["NCHW", "NHWC"])
@pytest.mark.parametrize("shape", [(2, 3, 7, 9), (1, 2, 8, 8), (3, 2, 5, 4), (1, 1, 2, 3)])
def test_max_pool_values_and_derivatives_equal_reduce_window_with_ties(layout, shape):
    """The pool's values, VJP and JVP are bit-equal to lax.reduce_window's (whose derivative
    XLA routes through select_and_scatter), also where windows hold tied maxima (integer
    inputs) and where odd trailing rows/columns are dropped."""
    rng = np.random.default_rng(sum(shape))
    x = rng.integers(-2, 3, size=shape).astype(np.float32)
    x[0, 0, :2, :2] = 1.0  # one window entirely tied
    x = jnp.asarray(x if layout == "NCHW" else x.transpose(0, 2, 3, 1))
    y_ref = _reduce_window_pool(x, layout)
    np.testing.assert_array_equal(np.asarray(max_pool_2x2(x, layout)), np.asarray(y_ref))
    g = jnp.asarray(rng.standard_normal(y_ref.shape).astype(np.float32))
    (dx,) = jax.vjp(lambda v: max_pool_2x2(v, layout), x)[1](g)
    (dx_ref,) = jax.vjp(lambda v: _reduce_window_pool(v, layout), x)[1](g)
    np.testing.assert_array_equal(np.asarray(dx), np.asarray(dx_ref))
    assert np.count_nonzero(np.asarray(dx)) == g.size  # one element per window gets it
    t = jnp.asarray(rng.standard_normal(x.shape).astype(np.float32))
    jv = jax.jvp(lambda v: max_pool_2x2(v, layout), (x,), (t,))[1]
    jv_ref = jax.jvp(lambda v: _reduce_window_pool(v, layout), (x,), (t,))[1]
    np.testing.assert_array_equal(np.asarray(jv), np.asarray(jv_ref))


def test_max_pool_rejects_maps_smaller_than_its_window():
    with pytest.raises(ValueError, match="spatial sizes >= 2"):
        max_pool_2x2(jnp.zeros((1, 3, 1, 4)), "NCHW")


def test_count_conv_flops_matches_xla():
    cfg = UNetConfig.compact(divisor=4, levels=(0, 1, 2, 3))
    variables = init_feature_extractor(cfg, jax.random.key(0))
    x = jnp.zeros((1, 32, 40, 3))
    compiled = (
        jax.jit(UNet(cfg).apply).lower({"params": variables["params"]["sat_net"]}, x).compile()
    )
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    if not cost or "flops" not in cost:
        pytest.skip("this XLA backend reports no flop count")
    analytic = count_conv_flops(cfg, (32, 40), count_padding=False)
    # XLA also counts bias adds, relus, pooling and the normalisation: ~1 % more here.
    assert analytic <= cost["flops"] <= 1.03 * analytic
    assert count_conv_flops(cfg, (32, 40)) > 1.05 * analytic  # padded taps matter at this size
    # VGG16 at 512x512, levels 0..2: the hand count of the benchmark (spec §4 shapes).
    assert count_conv_flops(UNetConfig.default(), (512, 512)) == 2 * 9 * (
        512**2 * (3 * 64 + 64 * 64)
        + 256**2 * (64 * 128 + 128 * 128)
        + 128**2 * (128 * 256 + 2 * 256 * 256)
        + 128**2 * (384 * 128 + 128 * 128)
        + 256**2 * (192 * 64 + 64 * 64)
        + 64**2 * 256
        + 128**2 * 128
        + 256**2 * 64
    )


@pytest.mark.parametrize(
    "kwargs",
    [
        {"variant": "fancy"},
        {"layout": "HWCN"},
        {"levels": ()},
        {"levels": (2, 1)},
        {"levels": (0, 4)},
        {"encoder_widths": (64, 128)},
        {"decoder_widths": ((128, 128), (64, 0), (32, 16))},
        {"precision": "ultra"},
    ],
)
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError, match="UNetConfig"):
        UNetConfig(**kwargs)


def test_bad_input_shape():
    init = UNet(UNetConfig.compact()).init  # the checks run at trace time: eval_shape suffices
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        jax.eval_shape(init, jax.random.key(0), jax.ShapeDtypeStruct((1, 3, 32, 32), jnp.float32))
    with pytest.raises(ValueError, match="H, W >= 8"):
        jax.eval_shape(init, jax.random.key(0), jax.ShapeDtypeStruct((1, 4, 32, 3), jnp.float32))


def test_config_is_hashable_and_normalised():
    a = UNetConfig.compact(levels=[0, 1, 2])
    b = UNetConfig.compact()
    assert a == b and hash(a) == hash(b)
    assert UNetConfig.compact().level_channels(0) == 32
    assert [UNetConfig.compact().level_channels(lv) for lv in (0, 1, 2)] == [32, 16, 8]


def test_auto_layout_resolves_to_nhwc_and_matches_explicit_layouts():
    from hiacc_jax.models.unet import resolve_layout

    assert UNetConfig().layout == "auto"
    assert resolve_layout("auto") == "NHWC"
    assert resolve_layout("NHWC") == "NHWC"
    cfg = UNetConfig.compact(divisor=8)
    variables = init_feature_extractor(cfg, jax.random.key(0))
    sat, grd = _images(1, (1, 32, 32, 3)), _images(2, (1, 16, 64, 3))
    outs = [
        _apply(dataclasses.replace(cfg, layout=lay), variables, sat, grd)
        for lay in ("auto", "NCHW")
    ]
    for a, b in zip(
        outs[0][0].feats + outs[0][1].feats, outs[1][0].feats + outs[1][1].feats, strict=True
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)


# Overhead reshape (the ground branch of the learned G2SP projection) ---------------------------


def _nchw_overhead_reference(x: np.ndarray) -> np.ndarray:
    """new[c, i, j] = old[c, i // 2, (i % 2) * (W / 2) + j], by explicit indexing (no reshape)."""
    B, C, H, W = x.shape
    out = np.empty((B, C, 2 * H, W // 2), x.dtype)
    for i in range(2 * H):
        for j in range(W // 2):
            out[:, :, i, j] = x[:, :, i // 2, (i % 2) * (W // 2) + j]
    return out


def test_overhead_reshape_is_the_nchw_row_major_reshape_in_both_layouts():
    from hiacc_jax.models.unet import overhead_reshape

    x = np.random.default_rng(0).normal(size=(2, 3, 4, 10)).astype(np.float32)  # NCHW
    want = _nchw_overhead_reference(x)
    assert want[0, 1, 1, 0] == x[0, 1, 0, 5] and want[0, 1, 2, 4] == x[0, 1, 1, 4]
    got = overhead_reshape(jnp.asarray(x), "NCHW")
    np.testing.assert_array_equal(np.asarray(got), want)
    got = overhead_reshape(jnp.asarray(x.transpose(0, 2, 3, 1)), "NHWC")
    np.testing.assert_array_equal(np.asarray(got).transpose(0, 3, 1, 2), want)
    with pytest.raises(ValueError, match="even width"):
        overhead_reshape(jnp.zeros((1, 2, 4, 5)), "NCHW")


def test_overhead_unet_squares_layouts_and_level0():
    plain_cfg = UNetConfig.compact(divisor=16, levels=(0, 1, 2, 3), layout="NHWC")
    variables = init_feature_extractor(plain_cfg, jax.random.key(5))
    params = {"params": variables["params"]["grd_net"]}
    x = _images(6, (2, 16, 64, 3))
    outs = {}
    for layout in ("NHWC", "NCHW"):
        cfg = dataclasses.replace(plain_cfg, layout=layout, overhead_reshape=True)
        outs[layout] = jax.jit(UNet(cfg).apply)(params, x)
    for k, level in enumerate(plain_cfg.levels):
        side = 2 * UNetConfig.level_hw(level, (16, 64))[0]
        for pyr in outs.values():
            assert pyr.feats[k].shape == (2, side, side, plain_cfg.level_channels(level))
            assert pyr.confs[k].shape == (2, side, side, 1)
        for a, b in zip(outs["NHWC"], outs["NCHW"], strict=True):
            np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), rtol=1e-5, atol=1e-6)
    plain = jax.jit(UNet(plain_cfg).apply)(params, x)
    # level 0 is the pooled encoder map itself: the overhead one is its NCHW reshape
    want = _nchw_overhead_reference(np.asarray(plain.feats[0]).transpose(0, 3, 1, 2))
    np.testing.assert_allclose(
        np.asarray(outs["NHWC"].feats[0]).transpose(0, 3, 1, 2), want, rtol=1e-5, atol=1e-7
    )
    # the decoder sees other maps: the finer levels change
    assert not np.allclose(
        np.asarray(outs["NHWC"].feats[1]).reshape(2, -1),
        np.asarray(plain.feats[1]).reshape(2, -1),
        atol=1e-3,
    )


def test_overhead_reshape_size_rule_and_validation():
    init = UNet(UNetConfig.compact(overhead_reshape=True)).init
    for hw in ((16, 60), (16, 32), (12, 48)):
        with pytest.raises(ValueError, match=rf"W == 4\*H.*{hw[0]}, {hw[1]}"):
            jax.eval_shape(init, jax.random.key(0), jax.ShapeDtypeStruct((1, *hw, 3), jnp.float32))
    jax.eval_shape(init, jax.random.key(0), jax.ShapeDtypeStruct((1, 8, 32, 3), jnp.float32))
    with pytest.raises(ValueError, match="UNetConfig.overhead_reshape"):
        UNetConfig(overhead_reshape=1)
    cfg = UNetConfig.compact(divisor=16)
    ext = FeatureExtractor(cfg, grd_config=dataclasses.replace(cfg, overhead_reshape=True))
    shapes = jax.eval_shape(
        ext.init,
        jax.random.key(0),
        jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32),
        jax.ShapeDtypeStruct((1, 16, 64, 3), jnp.float32),
    )
    plain = init_feature_extractor(cfg, jax.random.key(0))
    assert jax.tree.map(lambda a: a.shape, shapes) == jax.tree.map(jnp.shape, plain)
    bad = FeatureExtractor(cfg, grd_config=UNetConfig.compact(divisor=8))
    with pytest.raises(ValueError, match="only in overhead_reshape"):
        jax.eval_shape(
            bad.init,
            jax.random.key(0),
            jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32),
            jax.ShapeDtypeStruct((1, 16, 64, 3), jnp.float32),
        )
