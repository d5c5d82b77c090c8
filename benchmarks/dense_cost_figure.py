"""Figure: where the dense cost has its minimum, for a trained run's features and for raw RGB.

For the first ``--frames`` frames of a test split: the dense search's cost volume
(:func:`hiacc_jax.search.dense_cost` on the searched level, the LM's own renormalised cost) of
the run's U-Net features, its minimum over heading as an image over the translation grid (tile
cells of the level, u right = forward at heading 0, v down), the truth (white ×) and the
argmin (red ○) marked; a second row the same with raw RGB features (no network). Prints, per
frame, the argmin's and the truth's cost and the spread of the finite costs.

    PYTHONPATH=. python benchmarks/dense_cost_figure.py --run-dir /tmp/runs/cpu-1000 \
        --split test1 --frames 4 --out /tmp/runs/dense_cost_test1.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--split", default="test1")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hiacc_jax import inference as inf
    from hiacc_jax import search
    from hiacc_jax.eval.kitti import kitti_test_splits
    from hiacc_jax.inference import core
    from hiacc_jax.pose import Pose, PoseScale

    rec = json.loads((Path(args.run_dir) / "config.json").read_text())
    loc = inf.Localizer.from_checkpoint(args.run_dir)
    cfg = loc.config
    data = rec["data"]
    ds = kitti_test_splits(data["root"], cfg, sat_side_px=int(data["sat_side_px"]),
                           grd_hw=tuple(data["grd_hw"]), preset=data["preset"],
                           names=(args.split,))[args.split.capitalize()]
    scfg = inf.InferenceOptions(search="dense").search_config
    scale = PoseScale.of(cfg.lm)
    items = [ds.item(i) for i in range(args.frames)]
    sat = jnp.asarray(np.stack([it["sat"] for it in items]))
    grd = jnp.asarray(np.stack([it["grd"] for it in items]))
    K = jnp.asarray(np.stack([it["K"] for it in items]))
    hw = tuple(grd.shape[1:3])
    truth = Pose.from_normalized(np.stack([it["pose"] for it in items]), scale)
    rows = {
        "trained features": core.features(loc.params, sat, grd, cfg, "unet")[:2],
        "raw RGB": (core.rgb_pyramid(sat, cfg.lm.levels), core.rgb_pyramid(grd, cfg.lm.levels)),
    }
    fig, axes = plt.subplots(len(rows), args.frames, figsize=(3.2 * args.frames, 3.4 * len(rows)),
                             squeeze=False)
    for r, (name, (sf, gf)) in enumerate(rows.items()):
        dc = jax.jit(jax.vmap(lambda a, b, k: search.dense_cost(
            a, b, k, hw, cfg.sat_extent_m, cfg.lm, scfg)))(sf[scfg.level], gf[scfg.level], K)
        A = sf[scfg.level].shape[1]
        alpha = cfg.sat_extent_m / A
        for i in range(args.frames):
            cost = np.asarray(dc.cost[i])
            img = np.min(cost, axis=0)
            shift = np.asarray(dc.shift_px[i])
            h, v, u = np.unravel_index(np.argmin(cost), cost.shape)
            t = Pose(*(float(x[i]) for x in truth))
            hr = np.deg2rad(t.heading_deg)
            tu = (t.lon_m * np.cos(hr) - t.lat_m * np.sin(hr)) / alpha
            tv = -(t.lat_m * np.cos(hr) + t.lon_m * np.sin(hr)) / alpha
            finite = np.isfinite(cost)
            iu = int(np.clip(np.round(tu - shift[0]), 0, len(shift) - 1))
            iv = int(np.clip(np.round(tv - shift[0]), 0, len(shift) - 1))
            ih = int(np.argmin(np.abs(np.asarray(dc.heading_deg[i]) - t.heading_deg)))
            am = Pose(*(float(np.asarray(x[i])[h, v, u]) for x in dc.grid))
            print(json.dumps({
                "split": args.split, "frame": i, "features": name,
                "truth": [round(t.lon_m, 2), round(t.lat_m, 2), round(t.heading_deg, 2)],
                "argmin": [round(am.lon_m, 2), round(am.lat_m, 2), round(am.heading_deg, 2)],
                "cost_argmin": round(float(cost[h, v, u]), 4),
                "cost_at_truth_cell": round(float(cost[ih, iv, iu]), 4),
                "cost_min_max": [round(float(cost[finite].min()), 4),
                                 round(float(cost[finite].max()), 4)],
                "cost_median": round(float(np.median(cost[finite])), 4),
            }), flush=True)
            ax = axes[r, i]
            ext = [shift[0] - 0.5, shift[-1] + 0.5, shift[-1] + 0.5, shift[0] - 0.5]
            im = ax.imshow(np.where(np.isfinite(img), img, np.nan), extent=ext, cmap="viridis")
            ax.plot([tu], [tv], "wx", ms=10, mew=2, label="truth")
            ax.plot([shift[u]], [shift[v]], "o", mfc="none", mec="r", ms=10, mew=2,
                    label="argmin")
            ax.set_title(f"{name}\n{args.split} #{i}: err "
                         f"{np.hypot(am.lon_m - t.lon_m, am.lat_m - t.lat_m):.1f} m", fontsize=8)
            ax.set_xlabel("Δu (cells)", fontsize=7)
            ax.set_ylabel("Δv (cells)", fontsize=7)
            fig.colorbar(im, ax=ax, fraction=0.046)
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"dense cost (min over heading), level {scfg.level}, {args.run_dir}", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
