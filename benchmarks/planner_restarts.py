"""Planner-mode convergence with and without batch restarts, and Ipopt's check of the restarted answers.

    python benchmarks/planner_restarts.py [--check 40] [--time-rounds 5]
                                          [--out benchmarks/results/planner_restarts.json]

Built-in dense four-lane scene, the default grid of 1000 behavioural inputs, the planner's
projection in planner mode (float32, 100 iterations), through ``Planner.plan``:
``RestartConfig(at=0)`` (every sample on its own) against the default restarts
(``diffproj/restarts.py``). Reported: the share of samples with c_res <= 1e-2, how many
were restarted, and how many distinct feasible answers there are (rounded to 1 cm), so
that copies of a donor would show. Then, in float64, Ipopt (``reference.ipopt``) is
warm-started at ``--check`` random restarted answers with c_res <= 1e-2: if an answer is
a local solution of its own sample's projection problem, Ipopt stays there (the move
criterion of ``reference.compare``: <= 1e-2 relative) and does not find a lower
objective. Last, the cost: ``Planner.project`` with and without restarts, both compiled
first and then timed in alternation (``--time-rounds`` rounds of 4 calls; 0 skips it).
Results are written after every Ipopt solve (atomically), and a rerun with the same
settings resumes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from timing import time_calls  # benchmarks/timing.py


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", type=int, default=40, help="restarted feasible answers checked with Ipopt")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-rounds", type=int, default=5)
    ap.add_argument("--out", default="benchmarks/results/planner_restarts.json")
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from diffproj.behaviour import default_grid
    from diffproj.bench.summary import wilson_interval
    from diffproj.config import PlannerConfig, ProjectionConfig, RestartConfig
    from diffproj.io import atomic_write_json
    from diffproj.planner import Planner
    from diffproj.scene_json import builtin_scenes
    from reference.ipopt import ipopt_verdict, solve_projection_ipopt

    spec = next(s for s in builtin_scenes() if s.name == "four-lane-dense")
    p = jnp.asarray(default_grid(spec.scene, 1000).astype(np.float32))
    scene = spec.scene.astype(jnp.float32)
    runs = {}
    for name, restart in (("each sample on its own", RestartConfig(at=0.0)), ("batch restarts", RestartConfig())):
        planner = Planner(PlannerConfig(projection=ProjectionConfig().updated(iterations=100, history=False), restart=restart))
        r = planner.plan(scene, p)
        res = np.asarray(r.residual.total)
        ok = res <= 1e-2
        xi = np.asarray(r.xi)
        runs[name] = {"restart": restart.to_dict(), "share_le_1e-2": float(ok.mean()),
                      "feasible": int(ok.sum()), "restarted": int(np.asarray(r.restarted).sum()),
                      "distinct_feasible_answers_1cm": int(len(np.unique(np.round(xi[ok], 2), axis=0))),
                      "chosen_index": int(r.selection.index), "chosen_c_res": float(res[int(r.selection.index)])}
        keep = (xi, res, np.asarray(r.restarted), np.asarray(r.xi_star))
    xi, res, restarted, xi_star = keep
    rng = np.random.default_rng(args.seed)
    pool = np.flatnonzero(restarted & (res <= 1e-2))
    check = sorted(int(i) for i in rng.choice(pool, min(args.check, pool.size), replace=False))
    settings = {"scene": spec.name, "batch": 1000, "iterations": 100, "seed": args.seed, "checked_indices": check}
    result = {**settings, "runs": runs, "ipopt_warm_start": []}
    out = Path(args.out)
    if out.exists():
        old = json.loads(out.read_text())
        if all(old.get(k) == v for k, v in settings.items()):
            result["ipopt_warm_start"] = old.get("ipopt_warm_start", [])  # resume
    done = {row["index"] for row in result["ipopt_warm_start"]}
    config = Planner(PlannerConfig()).solver.config
    for i in check:
        if i in done:
            continue
        x = xi[i].astype(np.float64)
        r = solve_projection_ipopt(xi_star[i].astype(np.float64), spec.scene, config, xi0=x, max_wall_time_s=20.0)
        objective = 0.5 * float(np.sum((x - xi_star[i]) ** 2))
        result["ipopt_warm_start"].append({
            "index": i, "c_res": float(res[i]), "objective": objective, "ipopt_verdict": ipopt_verdict(r),
            "ipopt_objective": float(r.objective), "ipopt_max_violation": float(r.max_violation),
            "move": float(np.max(np.abs(r.xi - x)) / max(1.0, float(np.max(np.abs(r.xi)))))})
        atomic_write_json(args.out, result)
    rows = result["ipopt_warm_start"]
    stays = sum(row["move"] <= 1e-2 for row in rows)
    ratios = [row["objective"] / row["ipopt_objective"] for row in rows
              if row["ipopt_max_violation"] <= 1e-6 and row["ipopt_objective"] > 0]
    result["ipopt_move_le_1e-2"] = stays
    result["objective_ratio_median"] = float(np.median(ratios)) if ratios else None
    atomic_write_json(args.out, result)
    if args.time_rounds > 0:
        fns, times = {}, {}
        for name, run in runs.items():
            planner = Planner(PlannerConfig(projection=ProjectionConfig().updated(iterations=100, history=False),
                                            restart=RestartConfig.from_dict(run["restart"])))
            anchors = planner.behaviour_anchors(scene, p)
            fns[name] = jax.jit(lambda x, sc, pl=planner: pl.project(sc, x)[0].xi).lower(anchors, scene).compile()
            jax.block_until_ready(fns[name](anchors, scene))
            times[name] = []
        for _ in range(args.time_rounds):
            for name, fn in fns.items():
                times[name] += time_calls(fn, anchors, scene, repeats=4)
        result["project_ms_median"] = {name: 1e3 * float(np.median(t)) for name, t in times.items()}
        atomic_write_json(args.out, result)
        print("Planner.project, median ms: " + ", ".join(f"{n} {v:.1f}" for n, v in result["project_ms_median"].items()))
    for name, run in runs.items():
        print(f"{name:24s} share c_res <= 1e-2: {100 * run['share_le_1e-2']:5.1f} % ({run['feasible']} of 1000), "
              f"restarted {run['restarted']}, distinct feasible answers {run['distinct_feasible_answers_1cm']}")
    lo, hi = wilson_interval(stays, len(rows)) if rows else (float("nan"), float("nan"))
    print(f"Ipopt warm-started at {len(rows)} restarted feasible answers: moved <= 1e-2 on {stays} "
          f"({100 * lo:.0f}-{100 * hi:.0f} % at 95 %); objective / Ipopt's, median "
          f"{result['objective_ratio_median']}, max {max(ratios) if ratios else None}")
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
