"""Which ADMM iterates to polish from: the suite headline for every subset of checkpoints.

    python benchmarks/polish_starts.py [--cuts 100,250,500,750,1000] [--out benchmarks/results/polish_starts.json]

One float64 run of 1000 iterations (one penalty ramp) on the built-in suite, stopped at each
cut; ``diffproj.projection.polish.polish`` from each stopped iterate; then, for every subset of cuts, the
best polished answer per sample (``projection.best_start``) judged against the stored Ipopt
references of docs/figures/compare_full.jsonl. About 5 minutes on 2 cores (no Ipopt runs).
"""

from __future__ import annotations

import argparse
import itertools
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cuts", default="100,250,500,750,1000", help="iterations at which to polish (ascending)")
    ap.add_argument("--iterations", type=int, default=1000, help="length of the penalty ramp")
    ap.add_argument("--out", default="benchmarks/results/polish_starts.json")
    args = ap.parse_args(argv)
    try:
        cuts = sorted({int(c) for c in args.cuts.split(",")})
    except ValueError:
        print(f"--cuts: expected comma-separated integers, got {args.cuts!r}", file=sys.stderr)
        return 2
    if not cuts or cuts[0] < 1 or cuts[-1] > args.iterations:
        print(f"--cuts: each cut must be in 1..{args.iterations}, got {args.cuts!r}", file=sys.stderr)
        return 2
    import jax
    import jax.numpy as jnp
    import numpy as np

    from diffproj.config import ProjectionConfig
    from diffproj.io import atomic_write_json
    from diffproj.projection import ProjectionSolver, best_start
    from diffproj.projection.polish import polish as polish_one
    from diffproj.tolerances import tolerances_for
    from reference.suite_scores import load_stored, scores, suite_inputs

    suite = load_stored()
    tol = tolerances_for("float64").projection_residual
    with jax.enable_x64(True):
        solver = ProjectionSolver(ProjectionConfig().updated(iterations=args.iterations))
        xs, scenes = suite_inputs(suite)
        state = jax.vmap(solver.init)(xs, scenes)
        polish = jax.jit(jax.vmap(lambda x, s, a: polish_one(solver, x, s, a)))
        done, polished = 0, {}
        for cut in cuts:
            out = jax.jit(jax.vmap(lambda x, s, q, n=cut - done: solver.run(x, s, iterations=n, state=q)))(
                xs, scenes, state)
            state, done = out.state, cut
            polished[cut] = polish(xs, scenes, out.xi)
            print(f"polished from iteration {cut}", flush=True)
        rows = []
        for m in range(1, len(cuts) + 1):
            for subset in itertools.combinations(cuts, m):
                stack = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[polished[c] for c in subset])
                pick = jax.vmap(lambda r: best_start(r, tol), in_axes=1)(stack)
                best = jax.tree_util.tree_map(lambda a: a[pick, jnp.arange(pick.shape[0])], stack)
                sc = scores(suite, np.asarray(best.xi), np.asarray(xs))
                rows.append({"cuts": list(subset), **sc,
                             "headline_count": int(round(sc["headline_fraction"] * sc["obstacle_samples_with_reference"]))})
    atomic_write_json(args.out, {"iterations": args.iterations, "rows": rows})
    for r in rows:
        print(f"{','.join(map(str, r['cuts'])):>24}  headline {r['headline_count']} of "
              f"{r['obstacle_samples_with_reference']}  converged {r['converged_fraction']:.3f}")
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
