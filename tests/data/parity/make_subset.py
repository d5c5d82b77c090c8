"""Regenerate `core_subset.npz` (≤ 2 MB) from a full reference dump, for fresh clones.

    python tests/data/parity/make_subset.py [DUMP_DIR]   # default ../shared/parity

Keeps the geometry of levels 0-2, the features of levels 0 and 1, the fixed-pose projection of
level 0 (first 32 channels), one LM step per kept level and the grid_sample probe. The
15-step trajectories need level 2 and run only against the full dump.
"""

import os
import sys

import numpy as np

KEEP_LEVELS = (0, 1)
PROJ_CHANNELS = 32


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    default = os.path.join(here, "..", "..", "..", "..", "shared", "parity")
    src = sys.argv[1] if len(sys.argv) > 1 else default
    d = np.load(os.path.join(src, "peer_dump.npz"))
    out = {}
    for k in d.files:
        fixed = ("inputs/K_image", "inputs/K_256x1024", "fixed/pose")
        if k.startswith(("meta/", "probe/")) or k in fixed:
            out[k] = d[k]
    for level in range(3):
        for name in ("K_level", "xyz_grd_level", "grd_mask_level"):
            out[f"geometry/{name}{level}"] = d[f"geometry/{name}{level}"]
        for name in ("sat_uv_level", "duv_dpose_level", "proj_mask_level"):
            out[f"fixed/{name}{level}"] = d[f"fixed/{name}{level}"]
    for level in KEEP_LEVELS:
        for branch in ("sat", "grd"):
            out[f"features/{branch}_feat_level{level}"] = d[f"features/{branch}_feat_level{level}"]
            out[f"features/{branch}_conf_level{level}"] = d[f"features/{branch}_conf_level{level}"]
        for name in ("hessian", "gradient", "delta", "cost", "pose_out", "reset_draws"):
            out[f"fixed/lm_{name}_level{level}"] = d[f"fixed/lm_{name}_level{level}"]
    out["fixed/proj_feat_level0"] = d["fixed/proj_feat_level0"][:, :PROJ_CHANNELS]
    out["fixed/proj_jac_level0"] = d["fixed/proj_jac_level0"][:, :, :PROJ_CHANNELS]
    out["meta/subset_proj_channels"] = np.int32(PROJ_CHANNELS)
    path = os.path.join(here, "core_subset.npz")
    np.savez_compressed(path, **out)
    print(path, os.path.getsize(path) / 1e6, "MB")


if __name__ == "__main__":
    main()
