"""Scene files taken from driving: highway-env snapshots for ``reference.compare --scenes``.

    python -m reference.driving_scenes --out scenes.json [--episodes 4] [--seed 0]
        [--lanes 2 4] [--density 1.5 3.0] [--every 10] [--obstacle-free 4]

Each episode (protocol traffic of the ``cpu`` preset, seeds seed, seed + 1, ...) is driven by
highway-env's own IDM/MOBIL ego (``diffproj.planners.idm``: fast, and it meets the traffic
the planners meet on the same seed); every ``every``-th planning step the scene the planners
would see (``diffproj.sim.observe.observe``) is written in the format of
docs/scene-format.md, without behavioural inputs (compare samples them from the default
grid, ``--samples`` per scene, ``--seed``). ``--obstacle-free N`` adds N scenes of the same
roads without traffic, at random ego speeds. Scene names say where each comes from:
``drive-{lanes}l-d{density}-s{seed}-k{step}`` and ``free-{lanes}l-{i}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def driving_snapshots(lanes: int, density: float, seed: int, every: int) -> tuple[list, list[str]]:
    """SceneSpecs of one IDM episode, every ``every``-th planning step from step ``every``, and
    the names of the snapshots left out because the ego's speed was negative there
    (highway-env's IDM can roll back a few cm/s when it stops; the scene format wants
    vx >= 0)."""
    from diffproj.config import PlannerConfig
    from diffproj.planners import make_planner
    from diffproj.scene_json import SceneSpec
    from diffproj.sim.config import get_preset, projection_for
    from diffproj.sim.episode import run_episode

    sim = get_preset("cpu").sim.replace(lanes=int(lanes), vehicles_density=float(density))
    config = PlannerConfig(projection=projection_for(sim))
    planner = make_planner("idm", config, 1)
    specs, backwards = [], []

    def on_step(env, observed, plan, command):
        on_step.k += 1
        if on_step.k % every == 0:
            name = f"drive-{lanes}l-d{density:g}-s{seed}-k{on_step.k}"
            if float(np.asarray(observed.scene.ego)[0]) < 0.0:
                backwards.append(name)
            else:
                specs.append(SceneSpec(name=name, scene=observed.scene, behaviour=None, v_des_given=True))

    on_step.k = 0
    run_episode(planner, sim, int(seed), on_step=on_step)
    return specs, backwards


def obstacle_free_scenes(lanes: int, count: int, rng: np.random.Generator) -> list:
    """``count`` scenes of a ``lanes``-lane road (lane bounds the outer lane centres +- 1 m,
    4 m lanes, as observed from highway-env) with the ego in a random lane, no traffic."""
    from diffproj.scene import make_scene
    from diffproj.scene_json import SceneSpec

    out = []
    for i in range(count):
        ego_lane = int(rng.integers(0, lanes))
        centres = (np.arange(lanes) - ego_lane) * 4.0
        scene = make_scene(lanes=(float(centres[0] - 1.0), float(centres[-1] + 1.0)),
                           ego=(float(rng.uniform(0.0, 29.0)), 0.0, 0.0, 0.0), v_des=20.0)
        out.append(SceneSpec(name=f"free-{lanes}l-{i}", scene=scene, behaviour=None, v_des_given=True))
    return out


def main(argv=None) -> int:
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    ap = argparse.ArgumentParser(prog="python -m reference.driving_scenes", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="scene file to write (docs/scene-format.md)")
    ap.add_argument("--episodes", type=int, default=4, help="episodes per road and density (default 4)")
    ap.add_argument("--seed", type=int, default=0, help="first episode seed (default 0)")
    ap.add_argument("--lanes", type=int, nargs="+", default=[2, 4])
    ap.add_argument("--density", type=float, nargs="+", default=[1.5, 3.0])
    ap.add_argument("--every", type=int, default=10, help="a snapshot every this many planning steps (default 10)")
    ap.add_argument("--obstacle-free", type=int, default=4, help="obstacle-free scenes per road (default 4)")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.every < 1 or args.obstacle_free < 0:
        ap.error("--episodes and --every must be >= 1, --obstacle-free >= 0")
    from diffproj.scene_json import dump_scenes

    specs, backwards = [], []
    for lanes in args.lanes:
        for density in args.density:
            for e in range(args.episodes):
                got, left_out = driving_snapshots(lanes, density, args.seed + e, args.every)
                specs += got
                backwards += left_out
        specs += obstacle_free_scenes(lanes, args.obstacle_free, np.random.default_rng(args.seed + 1000 * lanes))
    Path(args.out).write_text(json.dumps(dump_scenes(specs), indent=1))
    print(f"{len(specs)} scenes written to {args.out}")
    if backwards:
        print(f"{len(backwards)} snapshots left out, the ego's speed negative there: {', '.join(backwards)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
