"""What a model's fixes know at the offsets a tracker meets (issue 14).

``python -m experiments.fix_response --run-dir RUN --data-root ROOT [--split test2]
[--offset-m 1.5] [--offset-deg 3] [--every 3] [--draws 1] [--region-m 2.5] [--region-deg 5]``

For every ``--every``-th frame of the split's drives (``--draws`` times) the satellite tile is
cut (from the drive's orthophoto, or on KITTI from the frame's own tile;
:func:`hiacc_jax.sequence.tracking.drive_maps`) around a pose offset from the truth by a known
``U(±offset)`` per DoF (lon, lat, heading), and the
model localizes in a region of ``±region`` (what :func:`hiacc_jax.sequence.tracking.track` gives a
converged track), with its LM alone and with the dense search. Printed per DoF
(:func:`hiacc_jax.sequence.tracking.offset_response`): the slope of the estimate on the offset (1:
it follows the truth; 0: it stays at the tile centre, reporting the prediction back), the median
error, the median error of answering "no offset" (the prediction itself), and the fraction of
frames where the fix is nearer the truth than that. A closed loop can only gain from fixes that
beat the prediction. Writes ``fix_response.json`` and ``fix_response.txt`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="python -m experiments.fix_response", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--run-dir", help="a training run of experiments.kitti (its best checkpoint)")
    ap.add_argument("--raw-rgb", action="store_true", help="raw RGB features (no network)")
    ap.add_argument("--data-root", required=True, help="the KITTI-layout root (e.g. a long world)")
    ap.add_argument("--split", default="test2", help="test1 | test2 (default test2)")
    ap.add_argument("--offset-m", type=float, default=1.5, help="U(±this) lon and lat, m")
    ap.add_argument("--offset-deg", type=float, default=3.0, help="U(±this) heading, deg")
    ap.add_argument("--region-m", type=float, default=2.5, help="search region ±m (lon, lat)")
    ap.add_argument("--region-deg", type=float, default=5.0, help="search region ±deg")
    ap.add_argument("--every", type=int, default=3, help="every this many frames of each drive")
    ap.add_argument("--draws", type=int, default=1, help="offsets drawn per frame (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the offsets")
    ap.add_argument("--sat-side", type=int, default=None, help="tile side, px (--raw-rgb)")
    ap.add_argument("--grd-hw", type=int, nargs=2, default=None, help="ground H W (--raw-rgb)")
    ap.add_argument("--levels", type=int, nargs="+", default=None, help="LM levels (--raw-rgb)")
    ap.add_argument("--n-iters", type=int, default=None, help="LM iterations per level")
    ap.add_argument("--out", default=None, help="output folder (default runs/fix-response-TIME)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap.parse_args(argv)


def run(argv=None) -> dict:
    from experiments.sequence import load_model
    from hiacc_jax import inference as inf
    from hiacc_jax import sequence as sq
    from hiacc_jax.data.kitti_layout import OXTS_FIELDS
    from hiacc_jax.pose import Pose, PoseScale
    from hiacc_jax.sequence import kalman as kf
    from hiacc_jax.sequence import tracking as tr

    args = parse_args(argv)
    for name in ("offset_m", "offset_deg", "region_m", "region_deg"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v > 0):
            raise SystemExit(f"--{name.replace('_', '-')} must be > 0, got {v}")
    if args.every < 1 or args.draws < 1:
        raise SystemExit(f"--every and --draws must be >= 1, got {args.every}, {args.draws}")
    if bool(args.run_dir) == bool(args.raw_rgb):
        raise SystemExit("pass one of --run-dir and --raw-rgb")
    t0 = time.perf_counter()
    ns = argparse.Namespace(raw_rgb=args.raw_rgb, weights=None, run_dir=args.run_dir,
                            n_iters=args.n_iters, levels=args.levels, sat_side=args.sat_side,
                            grd_hw=args.grd_hw)  # fmt: skip
    loc, sizes, _, what = load_model(ns)
    trained = PoseScale.of(loc.config.lm)
    region = PoseScale(min(args.region_m, trained.lon_m), min(args.region_m, trained.lat_m),
                       min(args.region_deg, trained.heading_deg))  # fmt: skip
    root = Path(args.data_root)
    split_list = root / f"{args.split}_files.txt"
    if not split_list.is_file():
        raise SystemExit(f"--split {args.split}: {split_list} does not exist")
    ds, inputs = sq.open_split(root, split_list, loc, sizes)
    small = tr.localizer_with_ranges(loc, region)
    dense = tr.dense_search_options(loc, inf.InferenceOptions())
    modes = {"lm": inf.InferenceOptions(), "dense": dense}
    rng = np.random.default_rng(args.seed)
    half = np.array([args.offset_m, args.offset_m, args.offset_deg])
    i_lat, i_lon = OXTS_FIELDS.index("lat"), OXTS_FIELDS.index("lon")
    offsets, estimates, where = [], {m: [] for m in modes}, []
    jobs = []
    for (day, drive), idx in sq.items_by_drive(ds).items():
        frames = [ds.entries[i].rel_path.split("/")[2][:-4] for i in idx]
        _, oxts, _ = sq.read_drive(root, day, drive, frames)
        origin = (float(oxts[0, i_lat]), float(oxts[0, i_lon]))
        truth = sq.camera_pose_from_oxts(oxts, origin)
        maps, _ = tr.drive_maps(root, day, drive, frames, oxts)
        cutter = tr.TileCutter(maps, origin, sizes["sat_side_px"])
        jobs += [(drive, frames[k], idx[k], truth[k], cutter, k)
                 for k in range(0, len(idx), args.every) for _ in range(args.draws)]
    it = jobs
    if not args.quiet:
        from tqdm import tqdm

        it = tqdm(jobs, desc="fix response", unit="frame")
    for drive, frame, i, t, cutter, k in it:
        o = rng.uniform(-1.0, 1.0, 3) * half
        centre = kf.tile_prior_from_truth(t, Pose(o[0], o[1], o[2]))
        sat, valid = cutter.cut(centre, k)
        if valid < 0.5:
            continue
        item = inputs.item(int(i))
        for m, opts in modes.items():
            r = small.localize(sat[None], item["grd"][None], np.asarray(item["K"])[None],
                               options=opts)  # fmt: skip
            estimates[m].append(np.asarray(r.pose.as_array()[0], np.float64))
        offsets.append(o)
        where.append([drive, frame])
    if len(offsets) < 10:
        raise SystemExit(f"only {len(offsets)} frames with a tile on the map; need >= 10")
    offsets = np.array(offsets)
    stats = {m: tr.offset_response(offsets, np.array(e)) for m, e in estimates.items()}
    lines = [f"fix response: model {what}; data {root} split {args.split}, {len(offsets)} frames; "
             f"offsets U(±{args.offset_m:g} m, ±{args.offset_m:g} m, ±{args.offset_deg:g}°), "
             f"region ±{region.lon_m:g} / ±{region.lat_m:g} m, ±{region.heading_deg:g}°",
             f"{'':6s}{'DoF':>8s} | {'slope':>6s} | {'fix err med':>11s} | "
             f"{'no-offset err med':>17s} | {'fix better':>10s}"]  # fmt: skip
    for m, st in stats.items():
        for dof, s in st.items():
            lines.append(f"{m:6s}{dof:>8s} | {s['slope']:6.2f} | {s['fix_error_median']:11.2f} | "
                         f"{s['zero_error_median']:17.2f} | {s['fix_better']:10.2f}")  # fmt: skip
    lines.append("(errors in m, m, deg; 'no-offset': the tile centre, i.e. the prediction)")
    text = "\n".join(lines)
    print(text, flush=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else Path(f"runs/fix-response-{stamp}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "fix_response.txt").write_text(text + "\n")
    record = {"argv": sys.argv if argv is None else list(argv), "model": what,
              "data_root": str(root), "split": args.split, "region": region._asdict(),
              "stats": stats, "frames": where, "offsets": offsets.tolist(),
              "estimates": {m: np.array(e).tolist() for m, e in estimates.items()},
              "wall_s": time.perf_counter() - t0}  # fmt: skip
    (out / "fix_response.json").write_text(json.dumps(record, indent=1))
    return {"stats": stats, "n": len(offsets), "out_dir": out}


def main(argv=None) -> int:
    run(argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
