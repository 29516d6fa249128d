"""Solver variants (penalty growth, fixed rho, solve mode) on the built-in suite, judged
against the stored Ipopt/SOCP references of docs/figures/compare_full.jsonl.

    python benchmarks/rho_growth.py [--out benchmarks/results/rho_growth.json]

float64, 1000 iterations unless stated. About 13 min on one core (no Ipopt runs), 5 of them the
paper's NumPy iteration.
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/rho_growth.json")
    args = ap.parse_args(argv)
    from diffproj.config import ProjectionConfig
    from diffproj.io import atomic_write_json
    from reference.suite_scores import load_stored, project_suite, scores

    suite = load_stored()
    variants = {
        "fixed rho (metric step)": (ProjectionConfig().updated(iterations=1000, rho_growth=(1.0, 1.0)), "run"),
        "fixed rho, 5000 it": (ProjectionConfig().updated(iterations=5000, rho_growth=(1.0, 1.0)), "run"),
        "growth (0.1, 10)": (ProjectionConfig().updated(iterations=1000, rho_growth=(0.1, 10.0)), "run"),
        "growth (0.03, 30)": (ProjectionConfig().updated(iterations=1000, rho_growth=(0.03, 30.0)), "run"),
        "growth (0.01, 100) default": (ProjectionConfig().updated(iterations=1000), "run"),
        "growth (0.01, 100), 3000 it": (ProjectionConfig().updated(iterations=3000), "run"),
        "default, solve mode (cap 3000)": (ProjectionConfig().updated(iterations=1000), "solve"),
        "the paper's iteration (reference/paper.py)": (ProjectionConfig().updated(iterations=1000), "paper"),
    }
    rows = {}
    for name, (cfg, mode) in variants.items():
        out = project_suite(suite, cfg, mode=mode)
        row = scores(suite, out.xi, out.xi_star, config=cfg)
        row.pop("failing", None)
        row["median_iterations"] = float(__import__("numpy").median(out.iterations))
        rows[name] = row
        print(f"{name:32s} headline {100 * row['headline_fraction']:5.1f} %  converged "
              f"{100 * row['converged_fraction']:5.1f} %  within|conv "
              f"{100 * (row['within_given_converged'] or 0):5.1f} %  obstacle-free pass "
              f"{100 * row['obstacle_free_pass_fraction']:5.1f} %  median it {row['median_iterations']:.0f}",
              flush=True)
        atomic_write_json(args.out, rows)
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
