"""How far any rescaling of a tracker's covariances could bring its per-drive coverage (issue 14).

``python -m experiments.coverage_bound RESULTS.json [RESULTS.json ...] [--band 0.90 0.98]``

Reads the per-frame records of closed-loop runs (``tracking_results.json`` of
``python -m experiments.sequence --closed-loop``): each drive's errors and the filter's σ per DoF
(lon, lat, heading, in the true camera's heading frame) after the run's warm-up. Prints per drive
its recorded 95 % coverage, the coverage from the σ alone (without the correlations the JSON does
not hold), and the range of one factor ``q`` of the covariances (``P → q P``) that would put its
coverage inside ``--band`` (:func:`hiacc_jax.sequence.tracking.coverage_band_scales`); then the
one factor and the per-DoF factors that put the most drives inside the band at once
(:func:`hiacc_jax.sequence.tracking.best_per_dof_scales`), chosen on these drives themselves. No
calibration measured on other drives can do better within that family: when even these put only
some drives in the band, "every drive in the band" needs a filter whose σ changes from drive to
drive the way its errors do, not a better calibration.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

FIELDS = ("lon_m", "lat_m", "heading_deg")


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="python -m experiments.coverage_bound", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("results", nargs="+", help="tracking_results.json files of closed-loop runs")
    ap.add_argument("--band", nargs=2, type=float, default=(0.90, 0.98), metavar=("LO", "HI"),
                    help="the coverage band (default 0.90 0.98)")  # fmt: skip
    return ap.parse_args(argv)


def read_drives(path: Path) -> list[dict]:
    """``[{"name", "coverage_95", "z2" (F, 3)}]`` of a closed-loop run's JSON: each drive's
    squared errors over the filter's σ per DoF after the run's warm-up; a SystemExit naming the
    file and the field when it is not such a record."""
    try:
        rec = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"{path}: cannot read a closed-loop record ({e})") from None
    try:
        warmup = int(rec["warmup_frames"])
        drives = rec["per_drive"]
        out = []
        for d in drives:
            err, sig = d["errors"]["closed_loop"], d["closed_loop_sigma"]
            e = np.array([[np.nan if v is None else v for v in err[f]] for f in FIELDS]).T
            s = np.array([[np.nan if v is None else v for v in sig[f]] for f in FIELDS]).T
            with np.errstate(divide="ignore", invalid="ignore"):
                z2 = (e / s)[warmup:] ** 2
            cover = d["coverage_95"]  # null in the strict JSON when it was not defined
            out.append({"name": f"{d['day']}/{d['drive']}",
                        "coverage_95": math.nan if cover is None else float(cover),
                        "z2": z2})  # fmt: skip
    except (KeyError, TypeError, ValueError) as e:
        raise SystemExit(f"{path}: not a closed-loop record of experiments.sequence "
                         f"(missing or bad {e})") from None  # fmt: skip
    if not out:
        raise SystemExit(f"{path}: no drive in the record")
    return out


def run(argv=None) -> dict:
    from hiacc_jax.inference.uncertainty import CHI2_95
    from hiacc_jax.sequence import tracking as tr

    args = parse_args(argv)
    band = tuple(args.band)
    if not 0.0 <= band[0] <= band[1] <= 1.0:
        raise SystemExit(f"--band {band[0]} {band[1]}: need 0 <= LO <= HI <= 1")
    drives = []
    for p in args.results:
        for d in read_drives(Path(p)):
            d["name"] = f"{p}: {d['name']}"
            drives.append(d)
    rows = []
    for d in drives:
        nees = np.sum(d["z2"], axis=1)
        ok = np.isfinite(nees)  # the frames with all three errors and σ finite
        if not ok.any():
            raise SystemExit(f"{d['name']}: no frame with a finite error and σ after the warm-up")
        cover_sigma = float(np.mean(nees[ok] <= CHI2_95[3]))
        lo, hi = tr.coverage_band_scales(nees, band)
        rows.append({"drive": d["name"], "coverage_95": d["coverage_95"],
                     "coverage_95_sigmas": cover_sigma, "q_band": [lo, hi]})  # fmt: skip
        print(f"{d['name']}: coverage {d['coverage_95']:.3f} (σ alone {cover_sigma:.3f}); "
              f"q for {band[0]:.2f}-{band[1]:.2f}: {lo:.3g}-{hi:.3g}", flush=True)
    # one factor: the q inside the most drives' intervals (an interval's ends are the candidates)
    ends = sorted({v for r in rows for v in r["q_band"] if math.isfinite(v)})
    one_q, one_n = math.nan, 0
    for q in ends:
        n = sum(r["q_band"][0] <= q < r["q_band"][1] for r in rows)
        if n > one_n:
            one_q, one_n = q, n
    q3, n3, cover3 = tr.best_per_dof_scales([d["z2"] for d in drives], band)
    print(f"one factor for all {len(rows)} drives: q = {one_q:.3g} puts {one_n} in the band "
          f"(every drive: {'possible' if one_n == len(rows) else 'impossible'})")
    print(f"per-DoF factors (lon, lat, heading) {', '.join(f'{v:.3g}' for v in q3)} put "
          f"{n3} of {len(rows)} in the band (coverage per drive "
          f"{', '.join(f'{c:.2f}' for c in cover3)})")
    return {"drives": rows, "one_factor": {"q": one_q, "in_band": one_n},
            "per_dof": {"q": [float(v) for v in q3], "in_band": n3,
                        "coverage": [float(c) for c in cover3]}}  # fmt: skip


if __name__ == "__main__":
    run()
