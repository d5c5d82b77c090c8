"""Tests of hiacc_jax.models.weights: reference checkpoints, torchvision VGG16, errors."""

import sys

import jax
import numpy as np
import pytest
from conftest import parity_dir

from hiacc_jax.config import UNetConfig
from hiacc_jax.models.unet import init_feature_extractor
from hiacc_jax.models.weights import (
    VGG16_ENCODER_INDICES,
    detect_checkpoint_layout,
    export_reference_state_dict,
    import_reference_weights,
    import_torchvision_vgg16,
    read_state_dict,
)

PARITY_DIR = parity_dir()  # the one resolved form (tests/conftest.py)
# torchvision VGG16 `features` convs: index -> (out, in).
VGG16_CONVS = {
    0: (64, 3),
    2: (64, 64),
    5: (128, 64),
    7: (128, 128),
    10: (256, 128),
    12: (256, 256),
    14: (256, 256),
    17: (512, 256),
    19: (512, 512),
    21: (512, 512),
    24: (512, 512),
    26: (512, 512),
    28: (512, 512),
}


@pytest.fixture(scope="module")
def compact_state_dict():
    """A random reference-layout state_dict for the compact net with level 3 (all 49 keys)."""
    cfg = UNetConfig.compact(levels=(0, 1, 2, 3))
    params = init_feature_extractor(cfg, jax.random.key(0))["params"]
    rng = np.random.default_rng(0)
    sd = {
        k: rng.standard_normal(v.shape).astype(np.float32)
        for k, v in export_reference_state_dict(params).items()
    }
    sd["damping"] = np.array([[0.1, 0.2, 0.3]], np.float32)
    return sd


def _check_matches(params, sd):
    """Every Flax leaf equals the state_dict tensor, OIHW -> HWIO, by explicit indexing."""
    names = {"sat_net": "SatFeatureNet", "grd_net": "GrdFeatureNet"}
    n = 0
    for branch, modules in params.items():
        for module, leaves in modules.items():
            if module.startswith("conv_dec"):
                tname = f"conv_dec{module[8]}.{module[10]}"
            elif module.startswith("conf"):
                tname = f"{module}.1"
            else:
                tname = module
            for leaf, value in leaves.items():
                t = sd[f"{names[branch]}.{tname}.{'weight' if leaf == 'kernel' else 'bias'}"]
                v = np.asarray(value)
                if leaf == "kernel":
                    o, i, kh, kw = (x - 1 for x in t.shape)
                    assert v.shape == (t.shape[2], t.shape[3], t.shape[1], t.shape[0])
                    assert v[kh, kw, i, o] == t[o, i, kh, kw] and v[0, 1, 0, o] == t[o, 0, 0, 1]
                    np.testing.assert_array_equal(v, t.transpose(2, 3, 1, 0))
                else:
                    np.testing.assert_array_equal(v, t)
                n += 1
    return n


# (a) reference checkpoints ------------------------------------------------------------------


def test_import_peer_weights_npz():
    path = PARITY_DIR / "peer_weights.npz"
    if not path.is_file():
        pytest.skip(f"{path} not found (set HIACC_PARITY_DIR)")
    sd = read_state_dict(path)
    assert len(sd) == 49 and detect_checkpoint_layout(sd) == "reference"
    out = import_reference_weights(path, UNetConfig.reference())
    assert _check_matches(out.params, sd) == 2 * (14 + 4 + 3)
    np.testing.assert_array_equal(out.damping, sd["damping"])
    assert out.unused_keys == tuple(
        sorted(
            f"{b}.{m}"
            for b in ("GrdFeatureNet", "SatFeatureNet")
            for m in ("conf3.1.weight", "conv_dec3.1.weight", "conv_dec3.3.weight")
        )
    )
    full = import_reference_weights(path, UNetConfig.default(levels=(0, 1, 2, 3), layout="NCHW"))
    assert full.unused_keys == () and _check_matches(full.params, sd) == 2 * 24


def test_import_npz_mapping_and_export_round_trip(tmp_path, compact_state_dict):
    cfg = UNetConfig.compact(levels=(0, 1, 2, 3))
    path = tmp_path / "w.npz"
    np.savez(path, **compact_state_dict)
    from_file = import_reference_weights(path, cfg)
    from_map = import_reference_weights(compact_state_dict, cfg)
    assert _check_matches(from_file.params, compact_state_dict) == 2 * 24
    for a, b in zip(
        jax.tree.leaves(from_file.params), jax.tree.leaves(from_map.params), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    back = export_reference_state_dict(from_file.params, from_file.damping)
    assert back.keys() == compact_state_dict.keys()
    for k, v in compact_state_dict.items():
        np.testing.assert_array_equal(back[k], v)


@pytest.mark.parametrize("wrapper", ["bare", "state_dict", "model_state_dict", "module_prefix"])
def test_import_pth_written_by_torch(tmp_path, compact_state_dict, wrapper):
    torch = pytest.importorskip("torch")
    sd = {k: torch.from_numpy(v.copy()) for k, v in compact_state_dict.items()}
    if wrapper == "module_prefix":
        obj = {f"module.{k}": v for k, v in sd.items()}
    elif wrapper == "bare":
        obj = sd
    else:
        obj = {wrapper: sd, "epoch": 3}
    path = tmp_path / "model_1.pth"
    torch.save(obj, path)
    out = import_reference_weights(path, UNetConfig.compact(levels=(0, 1, 2, 3)))
    assert _check_matches(out.params, compact_state_dict) == 2 * 24
    np.testing.assert_array_equal(out.damping, compact_state_dict["damping"])


def test_import_peer_weights_pth_matches_npz(tmp_path):
    torch = pytest.importorskip("torch")
    path = PARITY_DIR / "peer_weights.npz"
    if not path.is_file():
        pytest.skip(f"{path} not found (set HIACC_PARITY_DIR)")
    sd = read_state_dict(path)
    pth = tmp_path / "peer.pth"
    torch.save({"state_dict": {k: torch.from_numpy(v) for k, v in sd.items()}}, pth)
    cfg = UNetConfig.reference()
    a, b = import_reference_weights(path, cfg), import_reference_weights(pth, cfg)
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# (b) torchvision VGG16 -------------------------------------------------------------------------


def test_import_torchvision_vgg16_pth(tmp_path):
    torch = pytest.importorskip("torch")
    gen = torch.Generator().manual_seed(0)
    # The real file's `features` keys and shapes (the classifier, 120 M values, is left out).
    sd = {}
    for idx, (o, i) in VGG16_CONVS.items():
        sd[f"features.{idx}.weight"] = torch.randn(o, i, 3, 3, generator=gen)
        sd[f"features.{idx}.bias"] = torch.randn(o, generator=gen)
    path = tmp_path / "vgg16-397923af.pth"
    torch.save(sd, path)
    params = init_feature_extractor(UNetConfig.reference(), jax.random.key(1))["params"]
    new = import_torchvision_vgg16(path, params)
    for branch in ("sat_net", "grd_net"):
        for module in params[branch]:
            if module.startswith("conv") and not module.startswith("conv_dec"):
                idx = int(module[4:])
                w = sd[f"features.{idx}.weight"].numpy()
                np.testing.assert_array_equal(
                    np.asarray(new[branch][module]["kernel"]), w.transpose(2, 3, 1, 0)
                )
                np.testing.assert_array_equal(
                    np.asarray(new[branch][module]["bias"]), sd[f"features.{idx}.bias"].numpy()
                )
            else:  # decoders and confidence heads keep their init
                for leaf in params[branch][module]:
                    assert new[branch][module][leaf] is params[branch][module][leaf]
    assert sorted(
        int(m[4:]) for m in new["sat_net"] if m[:4] == "conv" and m[4:].isdigit()
    ) == list(VGG16_ENCODER_INDICES)
    # The input params are not modified.
    assert not np.array_equal(
        np.asarray(params["sat_net"]["conv0"]["bias"]), np.asarray(new["sat_net"]["conv0"]["bias"])
    )


# Errors ----------------------------------------------------------------------------------------


def test_missing_key(compact_state_dict):
    sd = dict(compact_state_dict)
    del sd["GrdFeatureNet.conv_dec2.3.weight"]
    with pytest.raises(ValueError, match=r"missing key 'GrdFeatureNet.conv_dec2.3.weight'"):
        import_reference_weights(sd, UNetConfig.compact())
    # ... but a missing level-3 key only matters when level 3 is configured.
    del sd["SatFeatureNet.conf3.1.weight"]
    sd["GrdFeatureNet.conv_dec2.3.weight"] = compact_state_dict["GrdFeatureNet.conv_dec2.3.weight"]
    assert import_reference_weights(sd, UNetConfig.compact()).params
    with pytest.raises(ValueError, match=r"missing key 'SatFeatureNet.conf3.1.weight'"):
        import_reference_weights(sd, UNetConfig.compact(levels=(0, 1, 2, 3)))


def test_wrong_shape_names_key_and_both_shapes(compact_state_dict):
    with pytest.raises(
        ValueError,
        match=r"'(Sat|Grd)FeatureNet\.\S+' has shape \(\d+, \d+, 3, 3\), "
        r"but the model \(config\) expects \(\d+, \d+, 3, 3\)",
    ):
        import_reference_weights(compact_state_dict, UNetConfig.reference())
    sd = dict(compact_state_dict)
    sd["GrdFeatureNet.conv7.bias"] = np.zeros(5, np.float32)
    with pytest.raises(ValueError, match=r"'GrdFeatureNet.conv7.bias' has shape \(5,\).*\(16,\)"):
        import_reference_weights(sd, UNetConfig.compact())
    sd = dict(compact_state_dict)
    sd["SatFeatureNet.conf0.1.weight"] = np.zeros((1, 32, 9), np.float32)
    with pytest.raises(ValueError, match=r"'SatFeatureNet.conf0.1.weight' .*4-D"):
        import_reference_weights(sd, UNetConfig.compact())
    vgg = {
        f"features.{i}.weight": np.zeros((o, c, 3, 3), np.float32)
        for i, (o, c) in VGG16_CONVS.items()
    }
    vgg.update({f"features.{i}.bias": np.zeros(o, np.float32) for i, (o, c) in VGG16_CONVS.items()})
    params = init_feature_extractor(UNetConfig.compact(), jax.random.key(0))["params"]
    with pytest.raises(
        ValueError, match=r"'features.0.weight' has shape \(64, 3, 3, 3\).*\(8, 3, 3, 3\)"
    ):
        import_torchvision_vgg16(vgg, params)


def test_unknown_layouts(compact_state_dict):
    cfg = UNetConfig.compact()
    with pytest.raises(ValueError, match="unknown kernel layout 'IOHW'"):
        import_reference_weights(compact_state_dict, cfg, kernel_layout="IOHW")
    with pytest.raises(ValueError, match="unknown checkpoint layout"):
        import_reference_weights({"encoder.0.weight": np.zeros((3, 3, 3, 3))}, cfg)
    with pytest.raises(ValueError, match="torchvision_vgg16 checkpoint"):
        import_reference_weights({"features.0.weight": np.zeros((64, 3, 3, 3))}, cfg)
    with pytest.raises(ValueError, match="reference checkpoint, not torchvision"):
        import_torchvision_vgg16(compact_state_dict, {})
    sd = dict(compact_state_dict, **{"SatFeatureNet.extra.weight": np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match="unknown keys.*SatFeatureNet.extra.weight"):
        import_reference_weights(sd, cfg)
    assert (
        import_reference_weights(sd, cfg, strict=False).unused_keys[-1]
        == "SatFeatureNet.extra.weight"
    )
    # HWIO-stored kernels (already Flax layout) load when declared as such.
    hwio = {
        k: (v.transpose(2, 3, 1, 0) if v.ndim == 4 else v) for k, v in compact_state_dict.items()
    }
    a = import_reference_weights(hwio, cfg, kernel_layout="HWIO")
    b = import_reference_weights(compact_state_dict, cfg)
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_file_errors(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        read_state_dict(tmp_path / "nope.pth")
    bad = tmp_path / "w.h5"
    bad.write_bytes(b"x")
    with pytest.raises(ValueError, match=r"unsupported weights file type '.h5'.*w.h5"):
        read_state_dict(bad)
    ints = tmp_path / "ints.npz"
    np.savez(ints, **{"SatFeatureNet.conv0.weight": np.zeros((64, 3, 3, 3), np.int64)})
    with pytest.raises(ValueError, match=r"ints.npz.*'SatFeatureNet.conv0.weight' has dtype int64"):
        read_state_dict(ints)
    pth = tmp_path / "m.pth"
    pth.write_bytes(b"not a pickle")
    monkeypatch.setitem(sys.modules, "torch", None)  # make `import torch` fail
    with pytest.raises(ImportError, match=r"m.pth.*pip install hiacc-jax\[torch\]"):
        read_state_dict(pth)


def test_torch_file_errors(tmp_path):
    torch = pytest.importorskip("torch")
    garbage = tmp_path / "g.pth"
    garbage.write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="cannot read .*g.pth"):
        read_state_dict(garbage)
    notdict = tmp_path / "t.pth"
    torch.save(torch.zeros(3), notdict)
    with pytest.raises(ValueError, match="t.pth holds a Tensor"):
        read_state_dict(notdict)
    mixed = tmp_path / "mixed.pth"
    torch.save({"SatFeatureNet.conv0.weight": torch.zeros(1), "epoch": 3}, mixed)
    with pytest.raises(ValueError, match="'epoch' is a int, not a tensor"):
        read_state_dict(mixed)
