"""The U-Nets' 3x3 convolution, with a weight gradient that XLA:CPU computes fast.

`conv3x3(x, kernel, layout, precision, weight_grad)` is the 3x3 / stride-1 / zero-pad-1
cross-correlation (kernel HWIO, activations NHWC or NCHW) that every layer of
:class:`hiacc_jax.models.unet.UNet` runs. Its value and its input gradient are XLA's own
(``lax.conv_general_dilated`` and that primitive's transpose). The weight gradient is where the
two ways differ:

* ``weight_grad="xla"``: the transpose XLA derives, a convolution of the input with the output
  gradient as a kernel of the image's size. On a GPU that is cuDNN's backward-filter kernel;
  XLA:CPU runs it 3-10x slower than the forward pass at full resolution (measured per layer,
  NHWC, 2-core AMD EPYC: ground conv2, 256x1024, 64->64 channels, forward 74 ms, weight
  gradient 717 ms; ``benchmarks/bench_conv_grad.py``). That is with XLA's default options:
  the training step compiles with YNNPACK for dots and convolutions
  (``hiacc_jax.train.CPU_TRAIN_COMPILER_OPTIONS``), which runs XLA's weight gradient far
  faster (that layer ~170 ms on 2026-12-25; all 28 layers 2.19 s against the blocked 1.95 s).
* ``weight_grad="blocked"``: the same sum,
  ``dW[dy, dx, i, o] = sum_{n, y, x} xpad[n, y + dy, x + dx, i] * g[n, y, x, o]``,
  as a scan over blocks of ``rows`` output rows of one sample: each block's nine shifted views
  of the (zero-padded) input stacked into a ``(9 C_in, rows W)`` matrix, multiplied by the
  block's ``(rows W, C_out)`` output gradient and accumulated in float32. A block is a few MB,
  so the product runs from cache at matrix-multiply speed (that layer: 717 -> 258 ms; all 28
  layers of both full-resolution U-Nets: 4.90 -> 2.27 s, in isolation). Equal to XLA's up to
  float32 summation order.

``weight_grad="auto"`` (what the U-Nets use unless configured) is "blocked" on CPUs for the
wide layers (``BLOCKED_MIN_CHANNEL_PAIRS``) and "xla" for the narrow ones and on other
backends. Inside the whole full-resolution training step the gain is smaller than the
isolated layers suggest (XLA overlaps and re-lays-out the backward there): 5.37 -> 4.85 s per
step in NCHW, 4.68 -> 4.62 s in NHWC (the default layout; four variants compiled in one
process and stepped in turn, 5 steps each). Only ``jax.grad``/``jax.vjp`` are supported through
a "blocked" convolution (``jax.custom_vjp``); forward-mode differentiation needs "xla".
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from hiacc_jax.config import UNET_CONV_WEIGHT_GRADS

#: The choices of `conv3x3`'s ``weight_grad``: those of ``UNetConfig.conv_weight_grad``.
WEIGHT_GRADS = UNET_CONV_WEIGHT_GRADS

#: Output rows per block of the blocked weight gradient: ~9 MB blocks for the widest layers at
#: full resolution, ~0.6 MB at the CPU scale; the best or within 10 % of the best of 4/8/16/32
#: for most layers at both scales (``benchmarks/bench_conv_grad.py``).
BLOCK_ROWS = 8

_PRECISIONS = {
    "default": lax.Precision.DEFAULT,
    "high": lax.Precision.HIGH,
    "highest": lax.Precision.HIGHEST,
}


#: "auto" uses the blocked weight gradient on CPUs for layers with at least this many
#: (input x output) channel pairs: the full-resolution VGG16 layers from 64 -> 64 up (in
#: isolation 1.3-3.8x faster than XLA's, except the 384 -> 128 decoder layer); the CPU scale's
#: narrow layers (<= 48 x 16) and the confidence heads (C_out = 1) keep XLA's: with every layer
#: blocked the CPU-scale step was slower (0.364 s against 0.343 s with XLA's everywhere and
#: 0.338 s with this rule), the scan's slicing not amortised on small maps.
BLOCKED_MIN_CHANNEL_PAIRS = 2048


def resolve_weight_grad(weight_grad: str, c_in: int | None = None, c_out: int | None = None) -> str:
    """The concrete method of ``weight_grad`` for a layer of ``c_in -> c_out`` channels on the
    current default backend ("auto": "blocked" on CPUs for ``c_in * c_out >=
    BLOCKED_MIN_CHANNEL_PAIRS``, else "xla"; without channels, the CPU choice for wide layers).
    """
    if weight_grad not in WEIGHT_GRADS:
        raise ValueError(f"conv weight_grad must be one of {WEIGHT_GRADS}, got {weight_grad!r}")
    if weight_grad != "auto":
        return weight_grad
    if jax.default_backend() != "cpu":
        return "xla"
    if c_in is not None and c_out is not None and c_in * c_out < BLOCKED_MIN_CHANNEL_PAIRS:
        return "xla"
    return "blocked"


def _conv(x: jax.Array, kernel: jax.Array, layout: str, precision: str) -> jax.Array:
    return lax.conv_general_dilated(
        x,
        kernel,
        window_strides=(1, 1),
        padding=((1, 1), (1, 1)),
        dimension_numbers=(layout, "HWIO", layout),
        precision=_PRECISIONS[precision],
    )


def conv3x3(
    x: jax.Array,
    kernel: jax.Array,
    layout: str = "NHWC",
    precision: str = "default",
    weight_grad: str = "auto",
) -> jax.Array:
    """3x3 / stride 1 / zero-pad 1 cross-correlation of ``x`` (``layout``) with ``kernel``
    (3, 3, C_in, C_out); output in ``layout`` and ``x``'s dtype (module docstring)."""
    if layout not in ("NHWC", "NCHW"):
        raise ValueError(f"conv3x3 layout must be NHWC or NCHW, got {layout!r}")
    if kernel.shape[:2] != (3, 3) or x.ndim != 4:
        raise ValueError(
            f"conv3x3 needs a 4-D input and a 3x3 kernel, got {x.shape}, {kernel.shape}"
        )
    if resolve_weight_grad(weight_grad, kernel.shape[2], kernel.shape[3]) == "xla":
        return _conv(x, kernel, layout, precision)
    return _conv_blocked(x, kernel, layout, precision)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv_blocked(x, kernel, layout, precision):
    return _conv(x, kernel, layout, precision)


def _conv_blocked_fwd(x, kernel, layout, precision):
    return _conv(x, kernel, layout, precision), (x, kernel)


def _conv_blocked_bwd(layout, precision, res, g):
    x, kernel = res
    (dx,) = jax.vjp(lambda a: _conv(a, kernel, layout, precision), x)[1](g)
    return dx, blocked_weight_grad(x, g, layout, precision).astype(kernel.dtype)


_conv_blocked.defvjp(_conv_blocked_fwd, _conv_blocked_bwd)


def blocked_weight_grad(
    x: jax.Array, g: jax.Array, layout: str, precision: str = "default", rows: int = BLOCK_ROWS
) -> jax.Array:
    """``dW`` (3, 3, C_in, C_out), float32, of the 3x3 / pad-1 convolution whose input is ``x``
    and whose output gradient is ``g`` (both in ``layout``), by row blocks (module docstring).
    """
    nchw = layout == "NCHW"
    h_ax, w_ax, c_ax = (2, 3, 1) if nchw else (1, 2, 3)
    n, H, W, ci = x.shape[0], x.shape[h_ax], x.shape[w_ax], x.shape[c_ax]
    co = g.shape[c_ax]
    want = (n, co, H, W) if nchw else (n, H, W, co)
    if g.shape != want:
        raise ValueError(f"blocked_weight_grad: x {x.shape} and g {g.shape} do not match")
    rows = max(1, min(rows, H))
    nb = -(-H // rows)
    extra = nb * rows - H  # zero rows appended to g (and x's padding) add nothing to the sum

    def pad_hw(a, h, w):
        widths = [(0, 0)] * 4
        widths[h_ax], widths[w_ax] = h, w
        return jnp.pad(a, widths)

    xp = pad_hw(x, (1, 1 + extra), (1, 1))
    gp = pad_hw(g, (0, extra), (0, 0))
    prec = _PRECISIONS[precision]
    dims = (((1,), (1,)), ((), ())) if nchw else (((0,), (0,)), ((), ()))

    def body(acc, idx):
        sample, row0 = idx // nb, (idx % nb) * rows
        if nchw:
            blk = lax.dynamic_slice(xp, (sample, 0, row0, 0), (1, ci, rows + 2, W + 2))[0]
            g_blk = lax.dynamic_slice(gp, (sample, 0, row0, 0), (1, co, rows, W))
            g_blk = g_blk.reshape(co, rows * W)
            cols = jnp.stack(
                [blk[:, dy : dy + rows, dx : dx + W] for dy in range(3) for dx in range(3)]
            ).reshape(9 * ci, rows * W)
        else:
            blk = lax.dynamic_slice(xp, (sample, row0, 0, 0), (1, rows + 2, W + 2, ci))[0]
            g_blk = lax.dynamic_slice(gp, (sample, row0, 0, 0), (1, rows, W, co))
            g_blk = g_blk.reshape(rows * W, co)
            cols = jnp.concatenate(
                [blk[dy : dy + rows, dx : dx + W, :] for dy in range(3) for dx in range(3)],
                axis=-1,
            ).reshape(rows * W, 9 * ci)
        prod = lax.dot_general(
            cols, g_blk, dims, precision=prec, preferred_element_type=jnp.float32
        )
        return acc + prod, None

    acc0 = jnp.zeros((9 * ci, co), jnp.float32)
    acc, _ = lax.scan(body, acc0, jnp.arange(n * nb))
    return acc.reshape(3, 3, ci, co)
