"""The production projection's feasibility under other ADMM penalties and iteration counts.

    python benchmarks/production_penalty.py [--preset paper] [--out benchmarks/results/production_penalty.json]

``reference.scoring.production_projection`` (float32, planner mode, batch restarts, the
judged inputs in a grid planning step's batch with its safety candidates) on four sets, each
answer judged by verify/judge.py with float32 bounds:
- ``suite``: the built-in suite's obstacle samples with a reference, the inputs stored in
  docs/figures/compare_full.jsonl (compare's production table counts the same 188);
- ``seed1000``, ``seed2000``: the same for the scenes from driving and their stored runs
  (compare_random.jsonl, compare_random_seed2000.jsonl);
- ``seed3000``: docs/figures/random_scenes_seed3000.json (``python -m reference.driving_scenes
  --episodes 1 --seed 3000``), never compared, every obstacle sample, the inputs drawn as
  compare draws them (4 per scene, seed 0); no reference is needed to judge feasibility.
Each variant changes only the penalties of ProjectionConfig's defaults (``rho_obstacle``,
``rho_acceleration``, ``rho_velocity``, ``rho_lane``: 100 each), in place of the preset's
(``Preset.projection_changes``: the paper preset's "rho 500, 500", chosen on the suite), or the
iteration count (the preset's by default). Not a timing benchmark: about half a
minute per variant and preset on 2 cores. Results are written atomically after every
variant; a rerun with the same preset resumes, one with another preset into the same file is
refused (exit 2).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"
VARIANTS = {
    "default (rho 100, 100)": {},
    "200 iterations": {"iterations": 200},
    "400 iterations": {"iterations": 400},
    "rho 200, 200": {"rho_acceleration": 200.0, "rho_obstacle": 200.0},
    "rho 300, 300": {"rho_acceleration": 300.0, "rho_obstacle": 300.0},
    "rho 500, 500": {"rho_acceleration": 500.0, "rho_obstacle": 500.0},
    "rho 700, 700": {"rho_acceleration": 700.0, "rho_obstacle": 700.0},
    "rho 1000, 1000": {"rho_acceleration": 1000.0, "rho_obstacle": 1000.0},
    "all four rho 300": {"rho_acceleration": 300.0, "rho_obstacle": 300.0, "rho_velocity": 300.0, "rho_lane": 300.0},
    "all four rho 500": {"rho_acceleration": 500.0, "rho_obstacle": 500.0, "rho_velocity": 500.0, "rho_lane": 500.0},
    "rho 1000, 100": {"rho_acceleration": 1000.0},
    "rho 1000, 300": {"rho_acceleration": 1000.0, "rho_obstacle": 300.0},
}
STORED = {"suite": None, "seed1000": ("random_scenes.json", "compare_random.jsonl"),
          "seed2000": ("random_scenes_seed2000.json", "compare_random_seed2000.jsonl")}
DRAWN = {"seed3000": "random_scenes_seed3000.json"}


def _problems():
    """{set name: [(scene, inputs (S, 2m))]}: the judged inputs of every obstacle sample."""
    from diffproj.scene_json import load_scenes
    from reference.scoring import drawn_inputs, stored_inputs
    from reference.suite import builtin_suite

    out = {}
    for name, files in STORED.items():
        if files is None:
            specs, run = {s.name: s for s in builtin_suite(samples_per_scene=4)}, "compare_full.jsonl"
        else:
            specs, run = {s.name: s for s in load_scenes(str(FIGURES / files[0])).specs}, files[1]
        out[name] = [(scene, inputs[ref]) for scene, inputs, ref in stored_inputs(FIGURES / run, specs) if ref.any()]
    for name, file in DRAWN.items():
        out[name] = drawn_inputs(load_scenes(str(FIGURES / file)).specs)
    return out


def _score(problems, changes: dict, preset: str) -> dict:
    import numpy as np

    from diffproj.config import ProjectionConfig
    from reference.scoring import production_projection
    from verify.judge import judge_batch

    changes = dict(changes)
    iterations = changes.pop("iterations", None)
    cfg = ProjectionConfig()  # ProjectionConfig's penalties, with the variant's changes (not the preset's)
    result = {}
    for name, rows in problems.items():
        feasible = total = 0
        worst: dict[str, int] = {}
        for scene, inputs in rows:
            run = production_projection(scene, inputs, cfg, preset, iterations=iterations,
                                        changes=tuple(changes.items()))
            for v in judge_batch(run.xi, scene, cfg, dtype="float32", xi_star=np.asarray(run.xi_star, np.float64)):
                total += 1
                feasible += bool(v.feasible)
                if not v.feasible:
                    group = max(v.groups, key=v.groups.get)
                    worst[group] = worst.get(group, 0) + 1
        result[name] = {"feasible": feasible, "samples": total, "infeasible_by_worst_group": worst}
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=("paper", "cpu"), default="paper")
    ap.add_argument("--out", default="benchmarks/results/production_penalty.json")
    args = ap.parse_args(argv)
    import diffproj

    diffproj.configure_cpu()
    from diffproj.io import RunLock, RunLockedError, atomic_write_json

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        lock = RunLock(out.parent, f".{out.name}.lock", what="results file").acquire()
    except RunLockedError as exc:
        print(f"production_penalty: {exc}", file=sys.stderr)
        return 2
    try:
        done = json.loads(out.read_text()) if out.exists() else {"preset": args.preset, "variants": {}}
        if done.get("preset") != args.preset:
            print(f"production_penalty: {out} holds preset {done.get('preset')!r}, not {args.preset!r}: "
                  "use another --out", file=sys.stderr)
            return 2
        problems = _problems()
        for label, changes in VARIANTS.items():
            if label not in done["variants"]:
                done["variants"][label] = {"changes": changes, "sets": _score(problems, changes, args.preset)}
                atomic_write_json(out, done)
            sets = done["variants"][label]["sets"]
            print(f"{args.preset:5s} {label:24s} " + "  ".join(
                f"{k} {v['feasible']:3d}/{v['samples']}" for k, v in sets.items()), flush=True)
    finally:
        lock.release()
    return 0


if __name__ == "__main__":
    sys.exit(main())
