"""The speed each sampler's behavioural inputs ask for, over the horizon, on scenes from driving.

    python docs/learning/speed_profiles.py      # the table in docs/results.md
    python docs/learning/speed_profiles.py --weights self-supervised=runs/mlp/mlp.eqx --out /tmp/mlp.json

Why the self-supervised planner drives slower than grid: what its network proposes, measured
before any projection or selection. On the scenes of ``docs/learned_convergence.py`` (IDM
snapshots, both roads, densities 1.5 / 2.5 / 3.0, seeds 0-2, every 15th planning step), each
sampler proposes its 250 samples as its planner does (``ProjectionPlanner.anchors``: the
clipped behavioural QP's anchors xi*; for the self-supervised planners row 0 is the network's
mean, the others that mean plus the planner's fixed noise), with the shipped weights (the
``-noproj`` networks were trained without the projection). Reported per sampler: the speed
||(xd, yd)|| of the anchors at t = 0, 1, 2, 4, 8 and 15 s (the horizon), as the median over
scenes of the mean over the samples (and, for the MLP, of its mean sample alone), relative
to the ego's speed at t = 0; and the share of samples slower at t = 1 s than the ego is at
t = 0. Writes docs/figures/speed_profiles.json and prints the Markdown table of
docs/results.md (``table``; tests/test_docs_tables.py checks the page against the JSON).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # docs/, for learned_convergence

TIMES = (0.0, 1.0, 2.0, 4.0, 8.0, 15.0)  # s
SAMPLERS = ("grid", "supervised", "self-supervised", "supervised-noproj", "self-supervised-noproj")


def table(summary: dict) -> str:
    """The Markdown table of docs/results.md from the JSON's summary."""
    lines = ["| sampler | " + " | ".join(f"t = {s:g} s" for s in TIMES) + " | samples slower at 1 s than the ego at 0 |",
             "|---|" + "---|" * (len(TIMES) + 1)]
    for name in SAMPLERS:
        s = summary[name]
        lines.append(f"| {name}, all samples | " + " | ".join(f"{v:+.2f}" for v in s["median_mean"])
                     + f" | {100 * s['slower_at_1s']:.1f} % |")
        if name.startswith("self-supervised"):
            lines.append(f"| {name}, the network's mean (row 0) | "
                         + " | ".join(f"{v:+.2f}" for v in s["median_first"]) + " | - |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3, help="IDM episodes per road and density (default 3)")
    ap.add_argument("--every", type=int, default=15, help="a snapshot every this many planning steps (default 15)")
    ap.add_argument("--batch", type=int, default=250, help="samples per sampler and scene (default 250)")
    ap.add_argument("--out", default="docs/figures/speed_profiles.json")
    ap.add_argument("--weights", action="append", default=[], metavar="NAME=FILE",
                    help="the network file for learned sampler NAME instead of the shipped one (repeatable)")
    args = ap.parse_args(argv)
    from learned_convergence import weights_files

    weights = weights_files(ap, args.weights, SAMPLERS[1:])

    from diffproj import configure_cpu

    configure_cpu()
    import jax.numpy as jnp
    from tqdm import tqdm

    from diffproj.basis import evaluate_axes, make_basis
    from diffproj.io import atomic_write_json
    from diffproj.learn.weights import load_planner_model
    from diffproj.sim.config import get_preset
    from diffproj.sim.settings import BenchSettings, planner_config
    from learned_convergence import proposal, scenes

    settings = BenchSettings(preset=get_preset("cpu"))
    models = {name: load_planner_model(name, weights.get(name)) for name in SAMPLERS if name != "grid"}
    rows = []
    for lanes, density, spec in tqdm(scenes(args.episodes, args.every), desc="scenes", unit="scene", file=sys.stderr):
        config = planner_config(settings, lanes, density)
        basis = make_basis(config.basis)
        t = np.linspace(0.0, config.basis.horizon, config.basis.num_samples)
        cols = [int(np.argmin(np.abs(t - s))) for s in TIMES]
        ego_speed = float(np.hypot(*np.asarray(spec.scene.ego)[:2]))
        row = {"scene": spec.name, "lanes": lanes, "density": density, "ego_speed": ego_speed, "samplers": {}}
        for name in SAMPLERS:
            _, xi_star, _ = proposal(name, config, args.batch, models.get(name), spec)
            xd, yd = evaluate_axes(xi_star, jnp.asarray(basis.Wd, jnp.float32))
            speed = np.hypot(np.asarray(xd), np.asarray(yd))[:, cols]  # (B, len(TIMES))
            row["samplers"][name] = {"mean": (speed.mean(axis=0) - ego_speed).tolist(),
                                     "first": (speed[0] - ego_speed).tolist(),
                                     "slower_at_1s": float(np.mean(speed[:, TIMES.index(1.0)] < ego_speed))}
        rows.append(row)
    summary = {name: {"median_mean": np.median([r["samplers"][name]["mean"] for r in rows], axis=0).round(2).tolist(),
                      "median_first": np.median([r["samplers"][name]["first"] for r in rows], axis=0).round(2).tolist(),
                      "slower_at_1s": round(float(np.mean([r["samplers"][name]["slower_at_1s"] for r in rows])), 3)}
               for name in SAMPLERS}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    checksums = {name: model.meta.get("sha256", "")[:16] for name, model in models.items()}
    atomic_write_json(out, {"settings": vars(args), "weights_sha256": checksums, "times_s": list(TIMES), "scenes": len(rows),
                            "median_ego_speed": float(np.median([r["ego_speed"] for r in rows])),
                            "summary": summary, "rows": rows})
    print(f"{len(rows)} scenes, median ego speed {np.median([r['ego_speed'] for r in rows]):.2f} m/s")
    print(table(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
