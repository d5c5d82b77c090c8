"""The command line of the synthetic dataset writer: ``python -m hiacc_jax.data.synthetic``."""

from __future__ import annotations

import argparse
import fractions
import json

from hiacc_jax.data.synthetic.dataset import write_dataset
from hiacc_jax.data.synthetic.town import TownConfig
from hiacc_jax.data.synthetic.world import OdometryNoise


def _fraction(text: str) -> fractions.Fraction:
    """A split part as a number or a ratio (``0.15``, ``6/13``), at least 0."""
    try:
        value = fractions.Fraction(text)
    except (ValueError, ZeroDivisionError):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a number or a ratio such as 6/13"
        ) from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} is negative")
    return value


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m hiacc_jax.data.synthetic",
        description="The synthetic world: a procedural 2.5-D town rendered as satellite tiles and "
        "KITTI-like views.",
    )
    ap.add_argument("out", help="output root (KITTI layout is written under it)")
    ap.add_argument("--frames", type=int, default=300, help="total frames over train/test1/test2")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames-per-drive", type=int, default=20)
    ap.add_argument(
        "--split-fractions",
        type=_fraction,
        nargs=3,
        default=None,
        metavar=("TRAIN", "TEST1", "TEST2"),
        help="parts of --frames for train / test1 / test2, e.g. 1/13 6/13 6/13 "
        "(default 0.7 0.15 0.15)",
    )
    ap.add_argument(
        "--town-side", type=float, default=TownConfig.side_m, help="built square side (m)"
    )
    ap.add_argument(
        "--ground-scale", type=float, default=1.0, help="ground image scale vs 1224x370"
    )
    ap.add_argument("--workers", type=int, default=1, help="rendering processes")
    ap.add_argument(
        "--orthophotos", action="store_true", help="also write orthophoto/<day>.png + .pgw"
    )
    ap.add_argument(
        "--no-objects", action="store_true", help="flat world: nothing above the ground"
    )
    ap.add_argument("--no-photometric", action="store_true", help="no domain gap (raw albedo)")
    ap.add_argument(
        "--long-test-drives",
        action="store_true",
        help="test drives routed through the network with turns and a stop (--frames-per-drive "
        "frames each, e.g. 300)",
    )
    ap.add_argument(
        "--odometry-noise",
        action="store_true",
        help="write noisy oxts speed / yaw rate (OdometryNoise defaults: dead reckoning drifts)",
    )
    ap.add_argument("--overwrite", action="store_true", help="replace a dataset already in OUT")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    split = {}
    if args.split_fractions is not None:
        if abs(sum(args.split_fractions) - 1) > 1e-6:
            ap.error(f"--split-fractions {' '.join(map(str, args.split_fractions))} must sum to 1")
        split["split_fractions"] = tuple(float(f) for f in args.split_fractions)
    summary = write_dataset(
        args.out,
        frames=args.frames,
        seed=args.seed,
        frames_per_drive=args.frames_per_drive,
        town=TownConfig(side_m=args.town_side),
        ground_scale=args.ground_scale,
        workers=args.workers,
        orthophotos=args.orthophotos,
        progress=not args.quiet,
        objects=not args.no_objects,
        photometric=not args.no_photometric,
        overwrite=args.overwrite,
        long_test_drives=args.long_test_drives,
        odometry_noise=OdometryNoise() if args.odometry_noise else None,
        **split,
    )
    print(json.dumps({k: summary[k] for k in ("frames", "ground_hw", "seconds")}))
    return 0
