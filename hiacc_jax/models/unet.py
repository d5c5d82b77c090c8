"""VGG16 U-Net feature networks of Shi & Li (CVPR 2022), in Flax (reference spec §4, §12).

One `UNet` maps an image batch to a feature pyramid; `FeatureExtractor` holds the satellite and the
ground branch (same architecture, separate weights). At the interface everything is channels-last:

* input  `images (B, H, W, 3)` float32 RGB in [0, 1];
* output `feats[k] (B, H_l, W_l, C_l)` for the k-th configured level `l`, with
  stride `s_l = 2 ** (3 - l)` (8/4/2/1 for levels 0/1/2/3) and sizes from floor-mode pooling
  (`H_0 = H // 8`, `H_1 = H // 4`, `H_2 = H // 2`, `H_3 = H`); each map globally L2-normalised per
  sample over all `H_l * W_l * C_l` values (eps 1e-12);
  `confs[k] (B, H_l, W_l, 1)` in (0, 1), computed from the un-normalised features.

Internally the convolutions run in `UNetConfig.layout` ("NHWC" or "NCHW"); the input is transposed
once and the outputs once. Kernels are always stored HWIO (Flax convention), whatever the layout,
so parameters are interchangeable between layouts.

Architecture (spec §4; VGG16 `features` indices in brackets; convs 3x3, stride 1, zero pad 1)::

    x2  = conv2(relu(conv0(x)))                       [0, 2]     w0 -> w0      1/1
    x3  = maxpool(x2)                                                          1/2
    x7  = conv7(relu(conv5(relu(x3))))                [5, 7]     w1 -> w1      1/2
    x8  = maxpool(x7)                                                          1/4
    x14 = conv14(relu(conv12(relu(conv10(relu(x8))))))[10,12,14] w2 x3        1/4
    x15 = maxpool(x14)            (reference)  |  maxpool(relu(x14))  (default) 1/8  level 0
    x18 = dec1(concat[up(x15), x8])     dec = relu, conv, relu, conv (no bias)  1/4  level 1
    x21 = dec2(concat[up(x18), x3])                                            1/2  level 2
    x24 = dec3(concat[up(x21), x2])     only built when level 3 is configured  1/1  level 3

with `(w0, w1, w2) = encoder_widths` (64, 128, 256 for VGG16). `up` is nearest-neighbour resizing
to the skip's size with PyTorch's index rule (`i // 2` for an exact x2, `floor(i * in / out)`
otherwise, which matters for odd sizes). Only the blocks and confidence heads that the configured
levels need are created and run (the reference computes dec3 / conf3 and discards them).

Variants (`UNetConfig.variant`); each difference of "default" from "reference":

1. Level-0 features: "reference" max-pools the *pre-activation* conv14 output (spec §14.6);
   "default" applies the ReLU first, as VGG16's own block output (what ImageNet weights expect).
2. Confidence: "reference" is `sigmoid(-sigmoid(conv(relu(x))))`, confined to (0.269, 0.5)
   (spec §14.5); "default" is `sigmoid(conv(relu(x)))`, the full (0, 1) range.
3. Input: "reference" feeds [0, 1] RGB straight into ImageNet-initialised VGG (spec §14.6);
   "default" normalises with the ImageNet mean (0.485, 0.456, 0.406) and std (0.229, 0.224, 0.225).

Everything else (weights layout, decoder, normalisation) is identical, so reference weights load
into either variant; but a network trained as one variant must be run as that variant (the
published checkpoints: "reference"). The fixes are reasoned (ImageNet VGG16 weights were trained on
normalised inputs and post-ReLU block outputs; the double sigmoid wastes the head's range), not yet
shown here to localise better.

Overhead reshape (`UNetConfig.overhead_reshape`, the ground branch of the learned "G2SP NN"
projection of the paper's Table 3; the reference's `VGGUnet_G2S`): every encoder map that feeds
the decoder or the output (x2, x3, x8, x15) is *reshaped*, not resampled, from (C, H, W) to
(C, 2H, W/2) with NCHW row-major semantics, `new[c, i, j] = old[c, i // 2, (i % 2) * (W/2) + j]`,
before the skip concatenations: the decoder then works on a square grid that the network has to
learn to fill with an overhead ("bird's-eye") view (:mod:`hiacc_jax.solvers.projections`). The
encoder itself still runs on the perspective image. The rule for image sizes: the input must
have `W == 4 * H` with `H` a multiple of 8 (a `ValueError` otherwise), so that every level is a
square of side `2 * H_l` (`H / 4`, `H / 2`, `H`, `2 * H` at levels 0..3; 64/128/256 for a 256x1024
image, the satellite levels of a 512 tile). Confidences are computed from the reshaped level
maps (the reference computes c0 from the un-reshaped x15; they are unused either way), so
`confs[k]` keeps the shape of `feats[k]`. Parameter shapes are unchanged.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from hiacc_jax.config import UNetConfig
from hiacc_jax.models.conv import conv3x3

#: ImageNet RGB statistics used by torchvision's VGG16 (for the "default" variant's input).
IMAGENET_MEAN_RGB = (0.485, 0.456, 0.406)
IMAGENET_STD_RGB = (0.229, 0.224, 0.225)

#: VGG16 encoder conv names (torchvision `features` indices) per block.
ENCODER_CONVS = (("conv0", "conv2"), ("conv5", "conv7"), ("conv10", "conv12", "conv14"))

_NORM_EPS = 1e-12


class FeaturePyramid(NamedTuple):
    """Per-level outputs of one branch, ordered as `UNetConfig.levels`, channels-last.

    feats[k]: (B, H_l, W_l, C_l) float32, unit global L2 norm per sample.
    confs[k]: (B, H_l, W_l, 1) float32 in (0, 1).
    """

    feats: tuple[jax.Array, ...]
    confs: tuple[jax.Array, ...]


# Layout-aware primitives -------------------------------------------------------------------


def resolve_layout(layout: str) -> str:
    """The concrete layout of ``UNetConfig.layout`` on the current default backend."""
    if layout == "auto":
        return "NHWC"
    return layout


def _channel_axis(layout: str) -> int:
    return 3 if layout == "NHWC" else 1


def _spatial_axes(layout: str) -> tuple[int, int]:
    return (1, 2) if layout == "NHWC" else (2, 3)


def max_pool_2x2(x: jax.Array, layout: str) -> jax.Array:
    """2x2 / stride-2 max-pool, floor mode (odd trailing rows/columns dropped), as torch.

    Values are those of ``lax.reduce_window(x, -inf, max, 2x2, 2x2, "VALID")``; the derivative
    routes each window's tangent from its *first* maximal element in row-major window order
    (the element XLA's ``select_and_scatter`` picks with ``ge``, and torch's choice), so
    gradients are the same too. Written as four strided views and a ``custom_jvp`` because
    XLA:CPU differentiates ``reduce_window`` through a variadic reduce-window with four index
    arrays (iotas) and a scatter, about a quarter of the CPU-scale step's operation time; here the
    derivative is one elementwise fusion each way (``benchmarks/profile_train.py``).
    """
    h_ax, w_ax = _spatial_axes(layout)
    h2, w2 = x.shape[h_ax] // 2, x.shape[w_ax] // 2
    if h2 < 1 or w2 < 1:
        raise ValueError(f"max_pool_2x2 needs spatial sizes >= 2, got {x.shape} ({layout})")
    with jax.named_scope("max_pool_2x2"):
        return _max_pool_2x2(x, layout)


def _pool_taps(x: jax.Array, layout: str) -> list[jax.Array]:
    """The four pooled-size views ``x[2i + dy, 2j + dx]``, (dy, dx) in row-major window order."""
    h_ax, w_ax = _spatial_axes(layout)
    h2, w2 = x.shape[h_ax] // 2, x.shape[w_ax] // 2
    taps = []
    for dy in (0, 1):
        for dx in (0, 1):
            start = [0] * x.ndim
            limit = list(x.shape)
            strides = [1] * x.ndim
            start[h_ax], limit[h_ax], strides[h_ax] = dy, dy + 2 * h2 - 1, 2
            start[w_ax], limit[w_ax], strides[w_ax] = dx, dx + 2 * w2 - 1, 2
            taps.append(lax.slice(x, start, limit, strides))
    return taps


def _first_max_masks(taps: list[jax.Array], y: jax.Array) -> list[jax.Array]:
    """Per tap: it holds the window's maximum and no earlier tap does."""
    masks, seen = [], None
    for t in taps:
        eq = t == y
        masks.append(eq if seen is None else eq & ~seen)
        seen = eq if seen is None else seen | eq
    return masks


def _max_of_taps(taps: list[jax.Array]) -> jax.Array:
    a, b, c, d = taps
    return jnp.maximum(jnp.maximum(a, b), jnp.maximum(c, d))


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _max_pool_2x2(x: jax.Array, layout: str) -> jax.Array:
    return _max_of_taps(_pool_taps(x, layout))


@_max_pool_2x2.defjvp
def _max_pool_2x2_jvp(layout, primals, tangents):
    (x,), (tx,) = primals, tangents
    taps = _pool_taps(x, layout)
    y = _max_of_taps(taps)
    masks = _first_max_masks(taps, y)
    ty = sum(
        jnp.where(m, t, jnp.zeros((), t.dtype))
        for m, t in zip(masks, _pool_taps(tx, layout), strict=True)
    )
    return y, ty


def nearest_indices(in_size: int, out_size: int) -> np.ndarray:
    """Source indices of PyTorch's `interpolate(mode="nearest")` along one axis (int32).

    Identity for equal sizes, `i >> 1` for an exact x2, otherwise
    `min(floor(i * float32(in / out)), in - 1)` computed in float32 as torch's CPU kernel does.
    """
    if in_size < 1 or out_size < 1:
        raise ValueError(f"nearest_indices needs positive sizes, got in={in_size}, out={out_size}")
    i = np.arange(out_size)
    if out_size == in_size:
        return i.astype(np.int32)
    if out_size == 2 * in_size:
        return (i >> 1).astype(np.int32)
    scale = np.float32(in_size) / np.float32(out_size)
    idx = np.floor(i.astype(np.float32) * scale).astype(np.int64)
    return np.minimum(idx, in_size - 1).astype(np.int32)


def resize_nearest(x: jax.Array, out_hw: tuple[int, int], layout: str) -> jax.Array:
    """Nearest-neighbour resize of the spatial axes to `out_hw` with torch's index rule."""
    for axis, out_size in zip(_spatial_axes(layout), out_hw, strict=True):
        in_size = x.shape[axis]
        if out_size == in_size:
            continue
        if out_size == 2 * in_size:
            x = jnp.repeat(x, 2, axis=axis)
        else:
            x = jnp.take(x, jnp.asarray(nearest_indices(in_size, out_size)), axis=axis)
    return x


def overhead_reshape(x: jax.Array, layout: str) -> jax.Array:
    """(C, H, W) -> (C, 2H, W/2) with NCHW row-major semantics in either layout:
    ``new[c, i, j] = old[c, i // 2, (i % 2) * (W / 2) + j]`` (module docstring).

    The spatial axes are adjacent and row-major in both NCHW and NHWC, so reshaping them alone
    (channels left where they are) is the same map.
    """
    h_ax, w_ax = _spatial_axes(layout)
    H, W = x.shape[h_ax], x.shape[w_ax]
    if W % 2:
        raise ValueError(f"overhead_reshape needs an even width, got a map of H, W = {H}, {W}")
    shape = list(x.shape)
    shape[h_ax], shape[w_ax] = 2 * H, W // 2
    return x.reshape(shape)


_COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def global_l2_normalize(x: jax.Array) -> jax.Array:
    """Divide each sample by its L2 norm over all non-batch axes: `x / max(||x||, 1e-12)`."""
    norm = jnp.sqrt(jnp.sum(jnp.square(x), axis=tuple(range(1, x.ndim)), keepdims=True))
    return x / jnp.maximum(norm, _NORM_EPS)


class Conv3x3(nn.Module):
    """3x3 / stride 1 / zero-pad 1 cross-correlation; kernel stored HWIO, any activation layout
    (:func:`hiacc_jax.models.conv.conv3x3`)."""

    features: int
    use_bias: bool
    layout: str = "NHWC"
    precision: str = "default"
    weight_grad: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        in_ch = x.shape[_channel_axis(self.layout)]
        kernel = self.param(
            "kernel",
            nn.initializers.variance_scaling(2.0, "fan_in", "truncated_normal"),
            (3, 3, in_ch, self.features),
            jnp.float32,
        )
        y = conv3x3(x, kernel.astype(x.dtype), self.layout, self.precision, self.weight_grad)
        if self.use_bias:
            bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
            shape = (1, 1, 1, -1) if self.layout == "NHWC" else (1, -1, 1, 1)
            y = y + bias.reshape(shape).astype(y.dtype)
        return y


class UNet(nn.Module):
    """One VGG16 U-Net branch (module docstring; reference spec §4).

    Parameter names follow the reference state_dict: `conv0` ... `conv14` (kernel + bias),
    `conv_dec{1,2,3}_{1,3}` (kernel), `conf{0..3}` (kernel).
    """

    config: UNetConfig
    #: the arithmetic of the convolutions (``"float32"`` or ``"bfloat16"``); parameters are
    #: float32 either way (cast per use), the outputs float32 (cast before the normalisation).
    dtype: str = "float32"

    @nn.compact
    def __call__(self, images: jax.Array) -> FeaturePyramid:
        """images: (B, H, W, 3) float32 RGB in [0, 1], NHWC. Returns a `FeaturePyramid`
        (float32 whatever ``dtype``)."""
        cfg = self.config
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"UNet expects images of shape (B, H, W, 3), got {images.shape}")
        if min(images.shape[1:3]) < 8:
            raise ValueError(f"UNet needs H, W >= 8 (three 2x2 pools), got {images.shape[1:3]}")
        if cfg.overhead_reshape:
            H, W = images.shape[1:3]
            if W != 4 * H or H % 8:
                raise ValueError(
                    "UNetConfig.overhead_reshape needs images with W == 4*H and H a multiple of 8 "
                    f"(every level then a square of side 2*H_l), got H, W = {H}, {W}"
                )
        if self.dtype not in _COMPUTE_DTYPES:
            raise ValueError(f"UNet.dtype={self.dtype!r} is not one of {tuple(_COMPUTE_DTYPES)}")
        layout = resolve_layout(cfg.layout)
        cax = _channel_axis(layout)
        conv = lambda name, ch, bias: Conv3x3(  # noqa: E731
            ch,
            bias,
            layout=layout,
            precision=cfg.precision,
            weight_grad=cfg.conv_weight_grad,
            name=name,
        )

        x = images.astype(jnp.float32)
        if cfg.variant == "default":
            x = (x - jnp.asarray(IMAGENET_MEAN_RGB)) / jnp.asarray(IMAGENET_STD_RGB)
        x = x.astype(_COMPUTE_DTYPES[self.dtype])
        if layout == "NCHW":
            x = jnp.transpose(x, (0, 3, 1, 2))
        relu = nn.relu
        w0, w1, w2 = cfg.encoder_widths

        x2 = conv("conv2", w0, True)(relu(conv("conv0", w0, True)(x)))
        x3 = max_pool_2x2(x2, layout)
        x7 = conv("conv7", w1, True)(relu(conv("conv5", w1, True)(relu(x3))))
        x8 = max_pool_2x2(x7, layout)
        x14 = conv("conv10", w2, True)(relu(x8))
        x14 = conv("conv14", w2, True)(relu(conv("conv12", w2, True)(relu(x14))))
        x15 = max_pool_2x2(relu(x14) if cfg.variant == "default" else x14, layout)

        if cfg.overhead_reshape:
            x2, x3, x8, x15 = (overhead_reshape(t, layout) for t in (x2, x3, x8, x15))
        by_level = {0: x15}
        skips = {1: x8, 2: x3, 3: x2}
        x = x15
        for level in range(1, cfg.max_level + 1):
            mid, out = cfg.decoder_widths[level - 1]
            skip = skips[level]
            up = resize_nearest(x, tuple(skip.shape[a] for a in _spatial_axes(layout)), layout)
            x = jnp.concatenate([up, skip], axis=cax)
            x = conv(f"conv_dec{level}_1", mid, False)(relu(x))
            x = conv(f"conv_dec{level}_3", out, False)(relu(x))
            by_level[level] = x

        feats, confs = [], []
        for level in cfg.levels:
            f = by_level[level]
            logit = conv(f"conf{level}", 1, False)(relu(f)).astype(jnp.float32)
            f = f.astype(jnp.float32)
            if cfg.variant == "reference":
                c = jax.nn.sigmoid(-jax.nn.sigmoid(logit))
            else:
                c = jax.nn.sigmoid(logit)
            f = global_l2_normalize(f)
            if layout == "NCHW":
                f = jnp.transpose(f, (0, 2, 3, 1))
                c = jnp.transpose(c, (0, 2, 3, 1))
            feats.append(f)
            confs.append(c)
        return FeaturePyramid(tuple(feats), tuple(confs))


class FeatureExtractor(nn.Module):
    """The satellite and ground U-Nets: same `UNetConfig`, separate weights.

    Parameters live under `sat_net` and `grd_net` (the reference's `SatFeatureNet` and
    `GrdFeatureNet`). Call as a whole, or one branch via `method=FeatureExtractor.sat` /
    `method=FeatureExtractor.grd`.

    `grd_config` (default: `config`) lets the ground branch differ in options that keep the
    parameter shapes, i.e. `overhead_reshape` (the learned G2SP projection); anything else must
    equal `config`, so `init_feature_extractor(config, ...)` initialises both branches.
    """

    config: UNetConfig
    grd_config: UNetConfig | None = None
    dtype: str = "float32"  # (see `UNet.dtype`)

    def setup(self):
        grd = self.config if self.grd_config is None else self.grd_config
        if dataclasses.replace(grd, overhead_reshape=self.config.overhead_reshape) != self.config:
            raise ValueError(
                "FeatureExtractor.grd_config may differ from config only in overhead_reshape; "
                f"got config={self.config!r}, grd_config={grd!r}"
            )
        self.sat_net = UNet(self.config, dtype=self.dtype)
        self.grd_net = UNet(grd, dtype=self.dtype)

    def __call__(
        self, sat_images: jax.Array, grd_images: jax.Array
    ) -> tuple[FeaturePyramid, FeaturePyramid]:
        """sat_images (B, A, A, 3), grd_images (B, H, W, 3), RGB in [0, 1] -> (sat, grd)."""
        return self.sat_net(sat_images), self.grd_net(grd_images)

    def sat(self, sat_images: jax.Array) -> FeaturePyramid:
        return self.sat_net(sat_images)

    def grd(self, grd_images: jax.Array) -> FeaturePyramid:
        return self.grd_net(grd_images)


def init_feature_extractor(config: UNetConfig, rng: jax.Array) -> dict:
    """Random variables `{"params": ...}` of a `FeatureExtractor(config)`.

    Same distributions as the modules' own initialisers (kernels: truncated-normal He / fan-in
    scaling, biases: zeros), but drawn with one RNG call for the whole tree: XLA:CPU compiles
    every distinct RNG call separately (~0.5 s each here), which made `model.init` take ~17 s.
    Values differ from `FeatureExtractor(config).init(rng, ...)` for the same key.
    """
    dummy = jax.ShapeDtypeStruct((1, 16, 16, 3), jnp.float32)
    shapes = jax.eval_shape(FeatureExtractor(config).init, jax.random.key(0), dummy, dummy)
    leaves, treedef = jax.tree.flatten_with_path(shapes)
    kernel_sizes = [int(np.prod(s.shape)) for path, s in leaves if _leaf_name(path) == "kernel"]
    flat = np.asarray(_truncated_normal_flat(rng, sum(kernel_sizes)))
    values, offset = [], 0
    for path, s in leaves:
        if _leaf_name(path) == "kernel":
            n = int(np.prod(s.shape))
            fan_in = int(np.prod(s.shape[:-1]))
            # variance_scaling(2, fan_in, truncated_normal): std of N(0,1) cut at +-2 is 0.8796.
            std = np.sqrt(2.0 / fan_in) / 0.87962566103423978
            values.append(jnp.asarray((flat[offset : offset + n] * std).reshape(s.shape)))
            offset += n
        else:
            values.append(jnp.zeros(s.shape, s.dtype))
    return jax.tree.unflatten(treedef, values)


def _leaf_name(path) -> str:
    return getattr(path[-1], "key", str(path[-1]))


@functools.partial(jax.jit, static_argnums=1)
def _truncated_normal_flat(rng: jax.Array, n: int) -> jax.Array:
    return jax.random.truncated_normal(rng, -2.0, 2.0, (n,), jnp.float32)


def conv_shapes(
    config: UNetConfig, image_hw: tuple[int, int]
) -> list[tuple[str, int, int, int, int]]:
    """`(name, H, W, C_in, C_out)` of every 3x3 convolution `UNet(config)` runs on `image_hw`."""
    w0, w1, w2 = config.encoder_widths
    hw = [tuple(image_hw)]  # full, 1/2, 1/4, 1/8 resolution (floor-mode pools)
    for _ in range(3):
        hw.append((hw[-1][0] // 2, hw[-1][1] // 2))
    convs = [
        ("conv0", *hw[0], 3, w0),
        ("conv2", *hw[0], w0, w0),
        ("conv5", *hw[1], w0, w1),
        ("conv7", *hw[1], w1, w1),
        ("conv10", *hw[2], w1, w2),
        ("conv12", *hw[2], w2, w2),
        ("conv14", *hw[2], w2, w2),
    ]
    level_hw = {0: hw[3], 1: hw[2], 2: hw[1], 3: hw[0]}
    skip_ch = {1: w1, 2: w0, 3: w0}
    ch = {0: w2}
    for level in range(1, config.max_level + 1):
        mid, out = config.decoder_widths[level - 1]
        convs.append((f"conv_dec{level}_1", *level_hw[level], ch[level - 1] + skip_ch[level], mid))
        convs.append((f"conv_dec{level}_3", *level_hw[level], mid, out))
        ch[level] = out
    for level in config.levels:
        convs.append((f"conf{level}", *level_hw[level], ch[level], 1))
    return convs


def count_conv_flops(
    config: UNetConfig, image_hw: tuple[int, int], count_padding: bool = True
) -> int:
    """FLOPs (2 per multiply-add) of all convolutions of one branch for one image of `image_hw`.

    Counts what `UNet` runs for `config` (encoder, the decoder blocks up to the largest configured
    level, one confidence head per configured level). `count_padding=True` counts all 9 taps per
    output (the usual dense count); False counts only taps inside the image, `(3H-2)(3W-2)` per
    channel pair, which is what XLA's cost analysis reports. Bias adds, ReLUs, pooling and the
    normalisation are not counted (< 1 % of the total).
    """
    macs = 0
    for _, h, w, cin, cout in conv_shapes(config, image_hw):
        taps = 9 * h * w if count_padding else (3 * h - 2) * (3 * w - 2)
        macs += taps * cin * cout
    return 2 * macs
