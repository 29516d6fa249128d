"""How well the projection converges from each sampler's inputs, on scenes from driving.

    python docs/learned_convergence.py                       # the figure of docs/results.md
    python docs/learned_convergence.py --episodes 1 --every 25 --out /tmp/quick   # a smoke run
    python docs/learned_convergence.py --weights self-supervised=runs/mlp/mlp.eqx --out /tmp/mlp

The paper's mechanism (its Table I): learned behavioural inputs aid the optimizer's
convergence. Measured here directly, with no driving in the loop:

- **Scenes**: snapshots of IDM episodes (``reference.driving_scenes.driving_snapshots``) on
  both roads at densities 1.5 / 2.5 / 3.0, seeds 0, 1, ... (the benchmark seeds; the
  networks' data came from seeds 1000-1031), every ``--every``-th planning step.
- **Samplers**: ``grid`` (the road-wide grid of the safe step), ``supervised`` (the shipped
  CVAE) and ``self-supervised`` (the shipped MLP; ``--weights NAME=FILE`` measures another
  network, e.g. one of a training sweep; ``--grid-share`` mixes the road-wide grid into the
  learned samplers as ``diffproj bench --grid-share`` does, ``--shift-std`` gives the
  learned samplers their shared shifts as ``diffproj bench --shift-std`` does), ``--batch`` samples each, as their planners
  propose them (``ProjectionPlanner.anchors``; no safety candidates, no warm start: the
  sampler's own samples), float32, the cpu preset's planner configuration of the road.
- **Projection**: ``Planner.project`` for K = 25 / 50 / 75 / 100 iterations (the penalty ramp
  spans K, as in a planner run of K iterations), with the batch restarts of the configuration
  and without them.

For each sampler, K and restart setting: the share of all samples with c_res <= 1e-2 m, the
scenes with at least one such sample (coverage), and, over the scenes that both the sampler and
grid cover, the median of the best feasible sample's meta-cost (``selection.meta_cost``: the
lower, the closer to v_des) for each of the two. Writes OUT.json (every number, per scene too)
and OUT.png; ``--summarise`` recomputes both from the scenes stored in OUT.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

SAMPLERS = ("grid", "supervised", "self-supervised")
ITERATIONS = (25, 50, 75, 100)
FEASIBLE = 1e-2  # m: the planners' feasibility threshold (SelectionConfig.feasible_residual)


def scenes(episodes: int, every: int) -> list[tuple[int, float, object]]:
    """(lanes, density, SceneSpec) of the IDM snapshots, seeds 0 .. episodes - 1."""
    from reference.driving_scenes import driving_snapshots

    out = []
    for lanes in (2, 4):
        for density in (1.5, 2.5, 3.0):
            for seed in range(episodes):
                specs, _ = driving_snapshots(lanes, density, seed, every)
                out += [(lanes, density, spec) for spec in specs]
    return out


def weights_files(ap: argparse.ArgumentParser, items: list[str], names) -> dict[str, str]:
    """{sampler: network file} from the --weights NAME=FILE items; ``ap.error`` (exit 2, one
    line) for an item that is not NAME=FILE with NAME one of ``names``."""
    weights = {}
    for item in items:
        name, _, path = item.partition("=")
        if name not in names or not path:
            ap.error(f"--weights {item}: expected NAME=FILE with NAME one of {list(names)}")
        weights[name] = path
    return weights


def proposal(name: str, config, batch: int, model, spec, grid_share: float = 0.0, shift_std=(0.0, 0.0)):
    """(device scene, anchors xi* (B, 2n), multipliers (B, 2n) or None), float32: the first
    planning step's samples of sampler ``name`` in ``spec``'s scene, as its planner proposes
    them (``ProjectionPlanner.anchors``: no safety candidates, no warm start), seed 0; a learned
    sampler with ``grid_share`` of its rows from the road-wide grid and the shared shifts
    ``shift_std`` (m/s, m)."""
    import jax.numpy as jnp

    from diffproj.planners import make_planner
    from diffproj.planners.base import StepContext

    planner = make_planner(name, config, batch, model=model, grid_share=0.0 if name == "grid" else grid_share,
                           shift_std=(0.0, 0.0) if name == "grid" else shift_std)
    planner.reset(0)
    proposed = planner.anchors(spec.scene, StepContext(step=0, dt=0.2, displacement=np.zeros(2)))
    scene = planner.device_scene(spec.scene)
    if proposed.behaviour is not None:
        xi_star = planner.planner.behaviour_anchors(scene, jnp.asarray(proposed.behaviour, jnp.float32))
    else:
        xi_star = jnp.asarray(proposed.xi_star, jnp.float32)
    return scene, xi_star, None if proposed.lam0 is None else jnp.asarray(proposed.lam0, jnp.float32)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3, help="IDM episodes per road and density (default 3)")
    ap.add_argument("--every", type=int, default=15, help="a snapshot every this many planning steps (default 15)")
    ap.add_argument("--batch", type=int, default=250, help="samples per sampler and scene (default 250)")
    ap.add_argument("--out", default="docs/figures/learned_convergence", help="OUT.json and OUT.png")
    ap.add_argument("--weights", action="append", default=[], metavar="NAME=FILE",
                    help="the network file for learned sampler NAME (supervised or self-supervised) instead of "
                         "the shipped one (repeatable)")
    ap.add_argument("--grid-share", type=float, default=0.0, metavar="FRACTION",
                    help="the learned samplers' share of the batch from the road-wide grid (diffproj bench "
                         "--grid-share; default 0: the network only)")
    ap.add_argument("--shift-std", default="0,0", metavar="SPEED,OFFSET",
                    help="the learned samplers' shared speed (m/s) and lateral (m) shifts (diffproj bench "
                         "--shift-std; default 0,0: none)")
    ap.add_argument("--summarise", action="store_true", help="only recompute the summary and figure from OUT.json")
    args = ap.parse_args(argv)
    weights = weights_files(ap, args.weights, SAMPLERS[1:])
    from diffproj.planners.learned import check_grid_share, check_shift_std

    try:
        check_grid_share(args.grid_share)
    except ValueError as exc:
        ap.error(f"--grid-share: {exc}")
    try:
        args.shift_std = check_shift_std(args.shift_std)
    except ValueError as exc:
        ap.error(f"--shift-std: {exc}")
    out = Path(args.out)
    if args.summarise:
        stored = json.loads(out.with_suffix(".json").read_text())
        return finish(stored["settings"], stored["scenes"], out)

    import equinox as eqx
    import jax
    from tqdm import tqdm

    from diffproj.learn.weights import load_planner_model
    from diffproj.planner import Planner
    from diffproj.selection import meta_cost
    from diffproj.sim.config import get_preset
    from diffproj.sim.settings import BenchSettings, planner_config

    @eqx.filter_jit
    def project(planner, scene, xi_star, lam0, iterations):
        state, _ = planner.project(scene, xi_star, lam0=lam0, iterations=iterations)
        total = state.history.total[:, -1]
        cost = meta_cost(state.xi, total, scene.v_des, planner.config.selection, planner.config.basis)
        return total, cost

    settings = BenchSettings(preset=get_preset("cpu"))
    models = {name: load_planner_model(name, weights.get(name)) for name in SAMPLERS if name != "grid"}
    snapshots = scenes(args.episodes, args.every)
    rows = []
    for lanes, density, spec in tqdm(snapshots, desc="scenes", unit="scene", file=sys.stderr):
        config = planner_config(settings, lanes, density)
        projectors = {"restarts": Planner(config),
                      "no restarts": Planner(config.replace(restart=config.restart.replace(at=0.0)))}
        row = {"scene": spec.name, "lanes": lanes, "density": density, "samplers": {}}
        for name in SAMPLERS:
            scene, xi_star, lam0 = proposal(name, config, args.batch, models.get(name), spec, args.grid_share,
                                            args.shift_std)
            result = {}
            for label, projector in projectors.items():
                for k in ITERATIONS:
                    total, cost = jax.device_get(project(projector, scene, xi_star, lam0, k))
                    ok = total <= FEASIBLE
                    result[f"{label}/{k}"] = {"feasible": int(ok.sum()), "batch": int(total.size),
                                              "best_cost": float(cost[ok].min()) if ok.any() else None,
                                              "median_residual": float(np.median(total))}
            row["samplers"][name] = result
        rows.append(row)
    settings_used = {k: v for k, v in vars(args).items() if k not in ("summarise", "weights")} | {
        "weights": {name: {"file": Path(model.path).name, "sha256": model.meta.get("sha256", "")[:16]}
                    for name, model in models.items()}}
    return finish(settings_used, rows, out)


def finish(settings: dict, rows: list[dict], out: Path) -> int:
    """Summary, OUT.json, OUT.png and the printed table of the scenes' rows."""
    from diffproj.io import atomic_write_json

    summary = summarise(rows)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out.with_suffix(".json"), {"settings": settings, "summary": summary, "scenes": rows})
    plot(summary, len(rows), out.with_suffix(".png"))
    print_table(summary, len(rows))
    print(f"{out.with_suffix('.json')}, {out.with_suffix('.png')}")
    return 0


def summarise(rows: list[dict]) -> dict:
    """Per sampler and 'restarts/K': the share of feasible samples, the covered scenes, and over
    the scenes that this sampler and grid both cover, the median best feasible meta-cost of each."""
    keys = list(rows[0]["samplers"]["grid"]) if rows else []
    summary: dict = {}
    for key in keys:
        for name in SAMPLERS:
            cells = [r["samplers"][name][key] for r in rows]
            feasible = sum(c["feasible"] for c in cells)
            total = sum(c["batch"] for c in cells)
            both = [r for r in rows if r["samplers"][name][key]["feasible"] > 0
                    and r["samplers"]["grid"][key]["feasible"] > 0]

            def median_cost(sampler, scenes=both):
                return float(np.median([r["samplers"][sampler][key]["best_cost"] for r in scenes])) if scenes else None

            summary.setdefault(name, {})[key] = {
                "feasible_samples": feasible, "samples": total, "share": feasible / max(total, 1),
                "covered_scenes": sum(c["feasible"] > 0 for c in cells), "scenes": len(cells),
                "scenes_with_grid": len(both), "median_best_cost": median_cost(name),
                "median_best_cost_grid": median_cost("grid")}
    return summary


def print_table(summary: dict, scenes: int) -> None:
    print(f"{'sampler':16s} {'setting':18s} {'share c_res<=1e-2':>18s} {'covered':>9s} "
          f"{'best cost: sampler / grid (scenes both cover)':>46s}")
    for name, cells in summary.items():
        for key, c in cells.items():
            cost = ("-" if c["median_best_cost"] is None else
                    f"{c['median_best_cost']:.3f} / {c['median_best_cost_grid']:.3f} ({c['scenes_with_grid']})")
            print(f"{name:16s} {key:18s} {100 * c['share']:17.1f}% {c['covered_scenes']:4d}/{scenes:<4d} {cost:>46s}")


def plot(summary: dict, scenes: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, color in zip(SAMPLERS, ("tab:blue", "tab:orange", "tab:green")):
        for label, style in (("restarts", "-"), ("no restarts", "--")):
            cells = [summary[name][f"{label}/{k}"] for k in ITERATIONS]
            axes[0].plot(ITERATIONS, [100 * c["share"] for c in cells], style, color=color, marker="o",
                         label=f"{name}, {label}")
            axes[1].plot(ITERATIONS, [c["covered_scenes"] for c in cells], style, color=color, marker="o")
    axes[0].set(xlabel="projection iterations", ylabel="samples with c_res <= 1e-2 (%)")
    axes[1].set(xlabel="projection iterations", ylabel=f"scenes with a feasible sample (of {scenes})")
    axes[0].legend(fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
