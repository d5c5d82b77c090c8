"""Benchmark: dense search + until-converged refinement at full resolution (issue 12: speed, and
the optimistix comparison).

``timing`` — random L2-normalised features of the default VGG U-Net's shapes (sat 64²×256 /
128²×128 / 256²×64, ground 32×128×256 / 64×256×128 / 128×512×64; KITTI K at 256×1024), jitted,
batch 1 and 4, median of ``--runs`` after a warm-up: the dense search on level 0 at steps 1, ½ and
¼ cell (its compiled temp memory from XLA's memory analysis), one refinement iteration at the
finest level, refinement of the top-k candidates (random features do not converge: ``max_steps``
bounds it, an upper bound), and the whole ``search_and_refine``.

``accuracy`` — raw-RGB scenes at full resolution (sat 512², ground 256×1024; the consistent scene
of tests/search_scenes.py and the render-then-pool scene of tests/lm_scenes.py), poses drawn over
the region: dense search + refinement, and refinement alone from priors 2 m / 2 m / 3° off with
the in-house accept/reject LM (finest level; coarse to fine) and with
``optimistix.least_squares(LevenbergMarquardt)`` on the finest level's residual vector: errors,
steps and wall time per solve.

``solvers`` — the same comparison on made scenes with the real feature shapes (64 channels at
the finest level), with time and compiled memory.

    PYTHONPATH=. python benchmarks/bench_search.py [timing|accuracy|solvers|all] [--runs 3]
        [--scenes 5] [--batches 1 4]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import CHANNELS, GRD_HW, SAT_SIDES, median_seconds, random_feature_pyramid

from hiacc_jax import constants, refine, search
from hiacc_jax.config import LMConfig
from hiacc_jax.pose import Pose, PoseScale

IMAGE_HW = constants.GRD_IMAGE_HW
EXTENT_M = constants.KITTI_SAT_EXTENT_M
CFG = LMConfig()
SCALE = PoseScale.of(CFG)
K_IMAGE = jnp.asarray(np.asarray(constants.REFERENCE_K_256x1024, np.float32))


def random_features(batch, seed=0):
    sats, grds = random_feature_pyramid(np.random.default_rng(seed), batch)
    K = jnp.asarray(np.asarray(constants.REFERENCE_K_256x1024, np.float32))
    return sats, grds, K


def scene_features(batch, seed=0):
    """Made scenes with the real shapes: a smooth C-channel texture (12 smooth random fields mixed
    to C channels) per level, each level's ground view rendered from it at a random pose in the
    region (tests/search_scenes.consistent_scene), L2-normalised. Returns (sats, grds, poses)."""
    from hiacc_jax import geometry, project_sat_to_grd
    from tests.lm_scenes import pool, texture

    rng = np.random.default_rng(seed)
    poses = np.stack([rng.uniform(-18, 18, batch), rng.uniform(-18, 18, batch),
                      rng.uniform(-8, 8, batch)], -1)
    sats, grds = [[] for _ in SAT_SIDES], [[] for _ in SAT_SIDES]
    for b in range(batch):
        base = np.concatenate([texture(512, 100 * seed + 4 * b + i) for i in range(4)], -1)
        for lvl, (A, hw, c) in enumerate(zip(SAT_SIDES, GRD_HW, CHANNELS, strict=True)):
            mix = rng.standard_normal((base.shape[-1], c)).astype(np.float32)
            sat = pool(base, 512 // A) @ mix
            K_l = geometry.scale_intrinsics(K_IMAGE, IMAGE_HW, hw, True)
            grd, _ = project_sat_to_grd(sat, K_l, hw, tuple(poses[b]),
                                        meters_per_pixel=EXTENT_M / A)
            sats[lvl].append(sat / np.linalg.norm(sat))
            grds[lvl].append(np.asarray(grd) / np.linalg.norm(np.asarray(grd)))
    return ([jnp.asarray(np.stack(x)) for x in sats], [jnp.asarray(np.stack(x)) for x in grds],
            poses)


def compiled(fn, *args):
    """(compiled function, its XLA temp + output memory in MiB)."""
    c = jax.jit(fn).lower(*args).compile()
    try:
        ma = c.memory_analysis()
        mib = (ma.temp_size_in_bytes + ma.output_size_in_bytes) / 2**20
    except Exception:  # noqa: BLE001 - not every backend reports it
        mib = float("nan")
    return c, mib


def row(batch, what, fn, args, runs):
    c, mib = compiled(fn, *args)
    t = median_seconds(c, *args, runs=runs)
    print(f"{batch:>5}  {what:<66} {t:>8.3f} {mib:>9.1f}", flush=True)
    return c


def timing(runs, batches=(1, 4)):
    print(f"\n{'batch':>5}  {'what':<66} {'time s':>8} {'temp MiB':>9}")
    for batch in batches:
        sats, grds, poses = scene_features(batch)
        grid = [(1, False), (1, True), (2, False), (4, False)] if batch == 1 else [(1, False)]
        for k, exact in grid:
            scfg = search.SearchConfig(level=0, subpixel=k, exact_border=exact)

            def dense(s, g, scfg=scfg):
                return jax.vmap(lambda a, b: search.dense_cost(
                    a, b, K_IMAGE, IMAGE_HW, EXTENT_M, CFG, scfg).cost)(s, g)

            shape = jax.eval_shape(dense, sats[0], grds[0]).shape[1:]
            what = (f"dense, level 0, step 1/{k} cell, {'exact' if exact else 'approx'} border, "
                    f"grid {shape}")
            row(batch, what, dense, (sats[0], grds[0]), 1 if k == 4 else runs)

        for level in (1, 2):
            def one_iter(s, g, level=level):
                def per(a, b):
                    inp = refine.prepare_inputs({level: a}, {level: b}, K_IMAGE, IMAGE_HW, EXTENT_M,
                                                CFG, (level,))[level]
                    return jax.vmap(lambda x: refine.lm.normal_equations(x, inp, CFG)[:3])(
                        jnp.zeros((4, 3), jnp.float32))
                return jax.vmap(per)(s, g)
            row(batch, f"one refinement iteration x 4 candidates, level {level}", one_iter,
                (sats[level], grds[level]), runs)

        for rc in (refine.RefineConfig(candidate_levels=None),
                   refine.RefineConfig(candidate_max_steps=30), refine.RefineConfig()):
            scfg = search.SearchConfig(level=0)

            def whole(s, g, rc=rc, scfg=scfg):
                return jax.vmap(lambda a, b: refine.search_and_refine(
                    a, b, K_IMAGE, IMAGE_HW, EXTENT_M, CFG, scfg, rc))(s, g)

            r = jax.jit(whole)(sats, grds)
            err = np.abs(np.asarray(r.pose.as_array()) - poses)
            steps = int(np.max(np.asarray(r.n_steps)))
            cand = (f"cand. L{rc.candidate_levels[0]} x{rc.candidate_max_steps}"
                    if rc.candidate_levels else f"cand. L2 x{rc.max_steps}")
            what = (f"search+refine top {scfg.top_k}, {cand} (winner {steps} it., err "
                    f"{err[:, :2].max():.2f} m {err[:, 2].max():.2f}°)")
            row(batch, what, whole, (sats, grds), runs)

    # The approximate border's error at full resolution (random features).
    sats, grds, K = random_features(1)
    vols = [search.dense_cost(sats[0][0], grds[0][0], K_IMAGE, IMAGE_HW, EXTENT_M, CFG,
                              search.SearchConfig(level=0, exact_border=e)) for e in (True, False)]
    both = np.asarray(vols[0].valid & vols[1].valid)
    err = np.abs(np.asarray(vols[0].cost - vols[1].cost))[both]
    spread = np.ptp(np.asarray(vols[0].cost)[both])
    print(f"approx vs exact border, level 0, random features: |Δcost| median {np.median(err):.2e}"
          f", p99 {np.quantile(err, 0.99):.2e}, max {err.max():.2e} (cost spread {spread:.3f})")


def _optimistix():
    try:
        import optimistix
    except ImportError:  # the comparison is optional once optimistix leaves the dependencies
        print("optimistix not installed: its rows are skipped")
        return None
    return optimistix


def accuracy(n_scenes):
    optx = _optimistix()

    from tests.search_scenes import consistent_scene, pooled_scene

    rng = np.random.default_rng(11)
    truth = np.stack([rng.uniform(-18, 18, n_scenes), rng.uniform(-18, 18, n_scenes),
                      rng.uniform(-7, 7, n_scenes)], -1)
    offset = rng.choice([-1.0, 1.0], truth.shape) * np.array([2.0, 2.0, 3.0])
    scfg = search.SearchConfig(level=0)

    def sr(rcfg):
        return jax.jit(lambda s, g, K: refine.search_and_refine(s, g, K, IMAGE_HW, EXTENT_M, CFG,
                                                                scfg, rcfg))

    def inhouse(rcfg):
        lv = rcfg.levels_for(CFG)

        def f(s, g, K, x0):
            inputs = refine.prepare_inputs(s, g, K, IMAGE_HW, EXTENT_M, CFG, lv)
            r = refine.refine(x0, inputs, CFG, rcfg)
            return r.pose_norm, r.n_steps
        return jax.jit(f)

    def optimistix_lm(rtol, atol, max_steps=100):
        solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)

        def f(s, g, K, x0):
            inp = refine.prepare_inputs(s, g, K, IMAGE_HW, EXTENT_M, CFG, (2,))[2]
            sol = optx.least_squares(lambda x, _: refine.residual_vector(x, inp, CFG), solver,
                                     x0, max_steps=max_steps, throw=False)
            return sol.value, sol.stats["num_steps"]
        return jax.jit(f)

    solvers = {
        "in-house LM, finest level": inhouse(refine.RefineConfig()),
        "in-house LM, levels 0-1-2": inhouse(refine.RefineConfig(levels=(0, 1, 2))),
    }
    if optx is not None:
        solvers["optimistix LM rtol=atol=1e-4"] = optimistix_lm(1e-4, 1e-4)
        solvers["optimistix LM rtol=atol=1e-6"] = optimistix_lm(1e-6, 1e-6)
    full = {"cand. L1 x10, winner L2 (default)": sr(refine.RefineConfig()),
            "every candidate on L2": sr(refine.RefineConfig(candidate_levels=None)),
            "every candidate on 0-1-2": sr(refine.RefineConfig(levels=(0, 1, 2),
                                                               candidate_levels=None))}
    for scene_name, make in (("consistent", consistent_scene), ("render-then-pool", pooled_scene)):
        out = {name: [] for name in list(full) + list(solvers)}
        for i, p in enumerate(truth):
            sats, grds, K = make(512, IMAGE_HW, tuple(p), seed=i)
            for name, f in full.items():
                jax.block_until_ready(f(sats, grds, K))
                t = time.perf_counter()
                r = jax.block_until_ready(f(sats, grds, K))
                dt = time.perf_counter() - t
                err = np.abs(np.asarray(r.pose.as_array()) - p)
                out[name].append((err, int(r.n_steps), dt))
            x0 = jnp.asarray(Pose.from_array(p + offset[i]).to_normalized(SCALE), jnp.float32)
            for name, f in solvers.items():
                jax.block_until_ready(f(sats, grds, K, x0))
                t = time.perf_counter()
                xi, n = jax.block_until_ready(f(sats, grds, K, x0))
                dt = time.perf_counter() - t
                err = np.abs(np.asarray(Pose.from_normalized(xi, SCALE).as_array()) - p)
                out[name].append((err, int(n), dt))
        print(f"\nscene: {scene_name}, {n_scenes} poses, full resolution, raw RGB")
        print(f"{'solver':<44} {'med lon m':>9} {'med lat m':>9} {'med deg':>8} {'max m':>7} "
              f"{'max deg':>8} {'steps':>6} {'time s':>7}")
        for name, rs in out.items():
            e = np.stack([r[0] for r in rs])
            kind = "search+refine" if name in full else "from 2m/2m/3°"
            print(f"{kind + ': ' + name:<44} {np.median(e[:, 0]):>9.3f} {np.median(e[:, 1]):>9.3f} "
                  f"{np.median(e[:, 2]):>8.3f} {e[:, :2].max():>7.3f} {e[:, 2].max():>8.3f} "
                  f"{np.median([r[1] for r in rs]):>6.0f} {np.median([r[2] for r in rs]):>7.3f}")


def solvers(n_scenes, runs):
    """In-house accept/reject LM vs optimistix.least_squares(LevenbergMarquardt) on the finest
    level of made scenes with the real feature shapes (level 2: 128x512 ground, 64 channels),
    from priors 2 m / 2 m / 3° off; one sample per call, jitted."""
    optx = _optimistix()

    sats, grds, poses = scene_features(n_scenes, seed=3)
    rng = np.random.default_rng(5)
    start = poses + rng.choice([-1.0, 1.0], poses.shape) * np.array([2.0, 2.0, 3.0])
    x0s = jnp.asarray(Pose.from_array(start).to_normalized(SCALE), jnp.float32)
    rcfg = refine.RefineConfig()

    def inp_of(s, g):
        return refine.prepare_inputs({2: s}, {2: g}, K_IMAGE, IMAGE_HW, EXTENT_M, CFG, (2,))

    def inhouse(s, g, x0):
        r = refine.refine(x0, inp_of(s, g), CFG, rcfg)
        return r.pose_norm, r.n_steps

    def make_optx(tol):
        solver = optx.LevenbergMarquardt(rtol=tol, atol=tol)

        def f(s, g, x0):
            inp = inp_of(s, g)[2]
            sol = optx.least_squares(lambda x, _: refine.residual_vector(x, inp, CFG), solver,
                                     x0, max_steps=100, throw=False)
            return sol.value, sol.stats["num_steps"]
        return f

    print(f"\nsolvers, level 2 (128x512 ground, 64 ch), {n_scenes} made scenes, from 2m/2m/3°")
    print(f"{'solver':<34} {'max lon/lat m':>13} {'max deg':>8} {'steps':>6} {'time s':>7}"
          f" {'temp MiB':>9}")
    entries = [("in-house accept/reject LM", inhouse)]
    if optx is not None:
        entries += [("optimistix LM rtol=atol=1e-4", make_optx(1e-4)),
                    ("optimistix LM rtol=atol=1e-6", make_optx(1e-6))]
    for name, fn in entries:
        c, mib = compiled(fn, sats[2][0], grds[2][0], x0s[0])
        errs, steps, times = [], [], []
        for b in range(n_scenes):
            args = (sats[2][b], grds[2][b], x0s[b])
            times.append(median_seconds(c, *args, runs=runs))
            xi, n = c(*args)
            errs.append(np.abs(np.asarray(Pose.from_normalized(xi, SCALE).as_array()) - poses[b]))
            steps.append(int(n))
        e = np.stack(errs)
        print(f"{name:<34} {e[:, :2].max():>13.3f} {e[:, 2].max():>8.3f} "
              f"{np.median(steps):>6.0f} {np.median(times):>7.3f} {mib:>9.1f}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("part", nargs="?", choices=("timing", "accuracy", "solvers", "all"),
                    default="all")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--scenes", type=int, default=5)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    args = ap.parse_args(argv)
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, "
          f"devices {jax.devices()}")
    if args.part in ("timing", "all"):
        timing(args.runs, tuple(args.batches))
    if args.part in ("accuracy", "all"):
        accuracy(args.scenes)
    if args.part in ("solvers", "all"):
        solvers(args.scenes, args.runs)


if __name__ == "__main__":
    main()
