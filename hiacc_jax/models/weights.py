"""Import PyTorch weights into the Flax parameters of `FeatureExtractor` (reference spec §4).

Two sources:

(a) the authors' checkpoints (`LM_S2GP.state_dict()`): keys
    `{SatFeatureNet,GrdFeatureNet}.conv{0,2,5,7,10,12,14}.{weight,bias}`,
    `*.conv_dec{1,2,3}.{1,3}.weight`, `*.conf{0,1,2,3}.1.weight` and `damping (1, 3)`;
    `import_reference_weights`.
(b) torchvision's ImageNet VGG16 (`vgg16-397923af.pth`, keys `features.N.{weight,bias}`);
    `import_torchvision_vgg16` copies features 0, 2, 5, 7, 10, 12, 14 into *both* encoders and
    leaves every other parameter as given (the paper's initialisation).

Files: `.pth`/`.pt`/`.tar` (needs the optional `torch` extra: `pip install hiacc-jax[torch]`) or
`.npz` with the same keys (e.g. the parity `peer_weights.npz`). A `.pth` may hold the state_dict
bare or under `state_dict` / `model_state_dict`, and its keys may carry DataParallel's `module.`
prefix. Torch conv weights are OIHW; Flax kernels here are HWIO (`kernel[kh, kw, i, o] =
weight[o, i, kh, kw]`).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hiacc_jax.config import UNetConfig
from hiacc_jax.models.unet import ENCODER_CONVS, FeatureExtractor

#: Reference state_dict prefix of each branch -> Flax submodule name.
BRANCHES = {"SatFeatureNet": "sat_net", "GrdFeatureNet": "grd_net"}
KERNEL_LAYOUTS = ("OIHW", "HWIO")
#: torchvision VGG16 `features` indices used by the encoder.
VGG16_ENCODER_INDICES = tuple(int(name[4:]) for block in ENCODER_CONVS for name in block)

_WRAPPER_KEYS = ("state_dict", "model_state_dict")
_REFERENCE_KEY = re.compile(
    r"^(SatFeatureNet|GrdFeatureNet)\."
    r"(conv(?:0|2|5|7|10|12|14)\.(?:weight|bias)|conv_dec[123]\.[13]\.weight|conf[0-3]\.1\.weight)$"
)
_TORCHVISION_KEY = re.compile(r"^(features|classifier)\.\d+\.(weight|bias)$")
_TORCH_HINT = "reading .pth files needs PyTorch: pip install hiacc-jax[torch]"


class ImportedWeights(NamedTuple):
    """Result of `import_reference_weights`.

    params: Flax params of `FeatureExtractor(config)`: `{"sat_net": ..., "grd_net": ...}`
      (use as `model.apply({"params": params}, sat, grd)`).
    damping: the checkpoint's `damping` tensor (1, 3) as float32 numpy, or None if absent.
    unused_keys: reference keys present in the checkpoint that `config` does not use (e.g. the
      `conv_dec3` / `conf3` weights when level 3 is not configured), sorted.
    """

    params: dict
    damping: np.ndarray | None
    unused_keys: tuple[str, ...]


# Reading files ------------------------------------------------------------------------------


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a state_dict from `.npz` or a torch file into `{key: float32 numpy array}`.

    Unwraps `state_dict` / `model_state_dict` wrappers and strips a `module.` prefix.
    Raises FileNotFoundError, ImportError (torch missing, for .pth) or ValueError (unreadable
    content), each naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            raw = {k: data[k] for k in data.files}
    elif path.suffix in (".pth", ".pt", ".tar", ".ckpt"):
        raw = _read_torch(path)
    else:
        raise ValueError(
            f"unsupported weights file type {path.suffix!r} for {path}: expected .npz or .pth/.pt"
        )
    return _clean_state_dict(raw, str(path))


def _read_torch(path: Path) -> dict:
    try:
        import torch
    except ImportError as err:
        raise ImportError(f"cannot read {path}: {_TORCH_HINT}") from err
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for bad / non-weights pickles
        raise ValueError(
            f"cannot read {path} as a torch state_dict (weights_only=True): {err}"
        ) from err
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path} holds a {type(obj).__name__}, not a state_dict mapping")
    for key in _WRAPPER_KEYS:
        if key in obj and isinstance(obj[key], Mapping):
            obj = obj[key]
            break
    out = {}
    for k, v in obj.items():
        if not isinstance(v, torch.Tensor):
            raise ValueError(
                f"{path}: entry {k!r} is a {type(v).__name__}, not a tensor "
                f"(expected a state_dict, possibly under one of {_WRAPPER_KEYS})"
            )
        out[k] = v.detach().cpu().numpy()
    return out


def _clean_state_dict(raw: Mapping, source: str) -> dict[str, np.ndarray]:
    if not raw:
        raise ValueError(f"{source}: the state_dict is empty")
    keys = list(raw)
    if all(k.startswith("module.") for k in keys):
        raw = {k[len("module.") :]: v for k, v in raw.items()}
    out = {}
    for k, v in raw.items():
        a = np.asarray(v)
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"{source}: tensor {k!r} has dtype {a.dtype}, expected floating point")
        out[k] = a.astype(np.float32)
    return out


def _as_state_dict(source, what: str) -> tuple[dict[str, np.ndarray], str]:
    if isinstance(source, Mapping):
        return _clean_state_dict(source, what), what
    return read_state_dict(source), str(source)


def detect_checkpoint_layout(state_dict: Mapping[str, object], source: str = "state_dict") -> str:
    """Return "reference" or "torchvision_vgg16" from the key names; ValueError if neither."""
    keys = list(state_dict)
    if any(_REFERENCE_KEY.match(k) for k in keys):
        return "reference"
    if "features.0.weight" in state_dict and all(_TORCHVISION_KEY.match(k) for k in keys):
        return "torchvision_vgg16"
    raise ValueError(
        f"{source}: unknown checkpoint layout; expected the reference keys "
        f"'SatFeatureNet.conv0.weight', ... or torchvision VGG16 keys 'features.0.weight', ...; "
        f"first keys: {sorted(keys)[:5]}"
    )


# Conversion ---------------------------------------------------------------------------------


def _check_kernel_layout(kernel_layout: str) -> None:
    if kernel_layout not in KERNEL_LAYOUTS:
        raise ValueError(
            f"unknown kernel layout {kernel_layout!r}: expected one of {KERNEL_LAYOUTS}"
        )


def _to_flax(
    array: np.ndarray,
    key: str,
    leaf: str,
    kernel_layout: str,
    expected_shape: tuple[int, ...],
    source: str,
) -> jax.Array:
    if leaf == "kernel":
        if array.ndim != 4:
            raise ValueError(
                f"{source}: {key!r} has shape {array.shape}, expected a 4-D conv weight "
                f"({kernel_layout})"
            )
        if kernel_layout == "OIHW":
            array = np.transpose(array, (2, 3, 1, 0))
    if tuple(array.shape) != tuple(expected_shape):
        shown = array.shape
        if leaf == "kernel" and kernel_layout == "OIHW":
            shown = tuple(array.shape[i] for i in (3, 2, 0, 1))
            want = tuple(expected_shape[i] for i in (3, 2, 0, 1))
        else:
            want = tuple(expected_shape)
        raise ValueError(
            f"{source}: {key!r} has shape {shown}, but the model (config) expects {want}"
            + (f" ({kernel_layout})" if leaf == "kernel" else "")
        )
    return jnp.asarray(array)


def _flax_to_reference_key(branch: str, module: str, leaf: str) -> str:
    prefix = {v: k for k, v in BRANCHES.items()}[branch]
    tleaf = "weight" if leaf == "kernel" else "bias"
    m = re.fullmatch(r"conv_dec(\d)_(\d)", module)
    if m:
        return f"{prefix}.conv_dec{m[1]}.{m[2]}.{tleaf}"
    if module.startswith("conf"):
        return f"{prefix}.{module}.1.{tleaf}"
    return f"{prefix}.{module}.{tleaf}"


def expected_param_shapes(config: UNetConfig) -> dict:
    """Param shapes of `FeatureExtractor(config)`: nested dict of ShapeDtypeStruct (no FLOPs)."""
    model = FeatureExtractor(config)
    sat = jax.ShapeDtypeStruct((1, 16, 16, 3), jnp.float32)
    variables = jax.eval_shape(model.init, jax.random.key(0), sat, sat)
    return variables["params"]


def import_reference_weights(
    source: str | os.PathLike | Mapping[str, object],
    config: UNetConfig,
    kernel_layout: str = "OIHW",
    strict: bool = True,
) -> ImportedWeights:
    """Build `FeatureExtractor(config)` params from an authors' checkpoint (spec §4 key names).

    Args:
      source: a `.pth`/`.npz` path or an in-memory `{key: array}` state_dict.
      config: the network configuration; widths must match the checkpoint (VGG16 for the
        published models), `variant` and `layout` are free.
      kernel_layout: layout of the stored conv weights, "OIHW" (torch) or "HWIO".
      strict: if True, keys that are neither reference keys nor `damping` are an error.

    Every parameter of the model must be present with the right shape (ValueError naming the key
    and both shapes, or the missing key); keys for levels the config does not use are returned in
    `unused_keys`.
    """
    _check_kernel_layout(kernel_layout)
    sd, name = _as_state_dict(source, "state_dict")
    layout = detect_checkpoint_layout(sd, name)
    if layout != "reference":
        raise ValueError(
            f"{name} is a {layout} checkpoint, not the authors' model; "
            "use import_torchvision_vgg16 for ImageNet VGG16 weights"
        )
    shapes = expected_param_shapes(config)
    used = set()
    params: dict = {}
    for branch, modules in shapes.items():
        params[branch] = {}
        for module, leaves in modules.items():
            params[branch][module] = {}
            for leaf, spec in leaves.items():
                key = _flax_to_reference_key(branch, module, leaf)
                if key not in sd:
                    raise ValueError(f"{name}: missing key {key!r} (needed by {config})")
                params[branch][module][leaf] = _to_flax(
                    sd[key], key, leaf, kernel_layout, spec.shape, name
                )
                used.add(key)
    unknown = sorted(k for k in sd if k != "damping" and not _REFERENCE_KEY.match(k))
    if strict and unknown:
        raise ValueError(f"{name}: unknown keys for the reference layout: {unknown[:10]}")
    unused = tuple(sorted(k for k in sd if k not in used and k != "damping"))
    damping = sd.get("damping")
    return ImportedWeights(params, None if damping is None else np.asarray(damping), unused)


def import_torchvision_vgg16(
    source: str | os.PathLike | Mapping[str, object],
    params: Mapping,
    kernel_layout: str = "OIHW",
) -> dict:
    """Copy torchvision VGG16 `features.{0,2,5,7,10,12,14}` into both encoders of `params`.

    Args:
      source: `vgg16-397923af.pth` (or a `.npz` / mapping with the same keys).
      params: `FeatureExtractor` params (`{"sat_net": ..., "grd_net": ...}`); decoders and
        confidence heads are returned unchanged.
      kernel_layout: "OIHW" (torch) or "HWIO".

    Returns a new params dict (the input is not modified). The encoder widths must be VGG16's
    (64, 128, 256), else a ValueError names the key and both shapes.
    """
    _check_kernel_layout(kernel_layout)
    sd, name = _as_state_dict(source, "state_dict")
    layout = detect_checkpoint_layout(sd, name)
    if layout != "torchvision_vgg16":
        raise ValueError(
            f"{name} is a {layout} checkpoint, not torchvision's VGG16; "
            "use import_reference_weights for the authors' models"
        )
    missing_branches = [b for b in BRANCHES.values() if b not in params]
    if missing_branches:
        raise ValueError(
            f"params lack the branches {missing_branches}; pass FeatureExtractor params "
            f"(keys {sorted(BRANCHES.values())}), not {{'params': ...}} or one UNet's params"
        )
    out = {b: {m: dict(leaves) for m, leaves in params[b].items()} for b in params}
    for index in VGG16_ENCODER_INDICES:
        module = f"conv{index}"
        for leaf, tleaf in (("kernel", "weight"), ("bias", "bias")):
            key = f"features.{index}.{tleaf}"
            if key not in sd:
                raise ValueError(f"{name}: missing key {key!r}")
            for branch in BRANCHES.values():
                if module not in out[branch] or leaf not in out[branch][module]:
                    raise ValueError(f"params[{branch!r}] has no {module}/{leaf}")
                spec = out[branch][module][leaf]
                out[branch][module][leaf] = _to_flax(
                    sd[key], key, leaf, kernel_layout, np.shape(spec), name
                )
    return out


def export_reference_state_dict(
    params: Mapping, damping: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Inverse of `import_reference_weights`: Flax params -> reference-named OIHW numpy arrays."""
    out = {}
    for branch, modules in params.items():
        if branch not in BRANCHES.values():
            raise ValueError(f"unknown branch {branch!r}: expected {sorted(BRANCHES.values())}")
        for module, leaves in modules.items():
            for leaf, value in leaves.items():
                a = np.asarray(value, dtype=np.float32)
                if leaf == "kernel":
                    a = np.ascontiguousarray(np.transpose(a, (3, 2, 0, 1)))
                out[_flax_to_reference_key(branch, module, leaf)] = a
    if damping is not None:
        out["damping"] = np.asarray(damping, dtype=np.float32)
    return out
