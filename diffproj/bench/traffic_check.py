"""Does the traffic crash by itself? The ego idles out of the way (it brakes straight to a
stop behind the platoon, which spawns ahead of it) for a whole episode, and the other cars
that crash without ever touching the ego are counted.

    python -m diffproj.bench.traffic_check --density 3.0 --episodes 50 --min-spawn-gap 5
    python -m diffproj.bench.traffic_check --density 3.0 --episodes 50 --min-spawn-gap 0

The episode keeps running after an ego contact (rare: only a car spawned a few metres ahead
of the ego can meet it); cars that touched the ego are left out of the count.
Prints one line per episode and a summary; ``--json`` writes both.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from ..io import atomic_write_json
from ..sim.collisions import traffic_crash_counts
from ..sim.config import SimConfig, get_preset
from ..sim.env import make_env


def min_bumper_gap(road) -> float:
    """Smallest same-lane bumper-to-bumper gap in m (negative: overlapping cars)."""
    by_lane: dict = {}
    for v in road.vehicles:
        by_lane.setdefault(v.lane_index, []).append(float(road.network.get_lane(v.lane_index)
                                                          .local_coordinates(v.position)[0]))
    gaps = [b - a - 5.0 for xs in by_lane.values() for a, b in zip(sorted(xs), sorted(xs)[1:])]
    return min(gaps) if gaps else float("inf")


def idle_episode(sim: SimConfig, seed: int) -> dict[str, Any]:
    """One episode with the ego idle; crash counts, the smallest spawn gap, the platoon length."""
    env = make_env(sim, a_max=8.0, steer_max=0.6)
    try:
        env.reset(seed=int(seed))
        base = env.unwrapped
        road = base.road
        gap = min_bumper_gap(road)
        xs = [float(v.position[0]) for v in road.vehicles]
        a_max = 8.0
        for _ in range(sim.steps):
            brake = min(a_max, float(base.vehicle.speed) / sim.dt) / a_max  # stop, never reverse
            env.step(np.array([-brake, 0.0], dtype=np.float32))
        counts = traffic_crash_counts(road)
        return {"seed": int(seed), "min_bumper_gap_m": round(gap, 3), "platoon_m": round(max(xs) - min(xs), 2),
                "ego_touched": bool(road.partners.get(0)), **counts}
    finally:
        env.close()


def main(argv=None) -> int:
    from diffproj._xla import configure_cpu

    configure_cpu()  # before the first JAX computation
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--density", type=float, default=3.0)
    p.add_argument("--lanes", type=int, default=4)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--min-spawn-gap", type=float, default=SimConfig().min_spawn_gap, help="m; 0: upstream spawn")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    sim = get_preset(args.preset).sim.replace(lanes=args.lanes, vehicles_density=args.density,
                                             min_spawn_gap=args.min_spawn_gap)
    rows = []
    for i in range(args.episodes):
        row = idle_episode(sim, args.seed + i)
        rows.append(row)
        print(row, file=sys.stderr)
    alone = np.array([r["traffic_crashes_without_ego"] for r in rows], dtype=float)
    summary = {
        "density": args.density, "lanes": args.lanes, "min_spawn_gap_m": args.min_spawn_gap,
        "preset": args.preset, "episodes": len(rows), "seeds": f"{args.seed}-{args.seed + len(rows) - 1}",
        "crashed_without_ego_per_episode": float(alone.mean()),
        "episodes_with_traffic_crash": int((alone > 0).sum()),
        "first_step_crashes_per_episode": float(np.mean([r["traffic_crashes_first_step"] for r in rows])),
        "episodes_ego_touched": int(sum(r["ego_touched"] for r in rows)),
        "min_bumper_gap_m": float(min(r["min_bumper_gap_m"] for r in rows)),
        "mean_platoon_m": float(np.mean([r["platoon_m"] for r in rows])),
    }
    print(summary)
    if args.json:
        atomic_write_json(args.json, {"summary": summary, "episodes": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
