"""The built-in comparison suite: >= 50 deterministic scenes with their behavioural inputs.

Categories (every scene is feasible at t = 0, so the exact solvers have something to find):
two- and four-lane roads at sparse, medium and dense traffic; adversarial corners
(standing start, an obstacle just outside the ego's ellipse, duplicate obstacles, a fast
car closing from behind, a car cutting in); and obstacle-free scenes. Scenes are drawn from
a fixed seed, so the suite is the same on every machine.
"""

from __future__ import annotations

import numpy as np

from diffproj.behaviour import constant_behaviour
from diffproj.config import ProjectionConfig
from diffproj.feasibility import infeasibility_reasons
from diffproj.scene import make_scene
from diffproj.scene_json import SceneSpec

LANE_WIDTH = 4.0  # m, as in highway-env
TRAFFIC = {"sparse": 3, "medium": 6, "dense": 10}  # obstacles per scene


def _road(lanes: int, ego_lane: int) -> tuple[float, float, np.ndarray]:
    """(lower, upper, lane centres) relative to the ego, which sits on lane ``ego_lane``."""
    centres = (np.arange(lanes) - ego_lane) * LANE_WIDTH
    return float(centres[0] - 1.0), float(centres[-1] + 1.0), centres


def _behaviours(rng: np.random.Generator, lower: float, upper: float, v_des: float, count: int) -> np.ndarray:
    """Mixed inputs: constant (speed, offset) pairs and random per-segment set-points."""
    half = count // 2
    speeds = rng.uniform(max(0.0, v_des - 12.0), v_des + 6.0, half)
    offsets = rng.uniform(lower + 1.0, upper - 1.0, half)
    const = constant_behaviour(speeds, offsets)
    rest = count - half
    seg_v = np.clip(rng.uniform(v_des - 12.0, v_des + 6.0, (rest, 4)), 0.0, None)
    seg_y = rng.uniform(lower + 1.0, upper - 1.0, (rest, 4))
    seg_y[:, 0] = 0.0
    return np.concatenate([const, np.concatenate([seg_v, seg_y], 1)], 0)


def _traffic(rng, centres, count, ego_speed, cfg: ProjectionConfig):
    obstacles = []
    tries = 0
    while len(obstacles) < count and tries < 1000:
        tries += 1
        x = float(rng.uniform(-40.0, 60.0))
        y = float(rng.choice(centres) + rng.uniform(-0.4, 0.4))
        if (x / cfg.problem.ellipse_a) ** 2 + (y / cfg.problem.ellipse_b) ** 2 <= 1.2:
            continue
        if any(abs(x - o[0]) < 8.0 and abs(y - o[1]) < 2.0 for o in obstacles):
            continue
        obstacles.append((x, y, float(rng.uniform(0.6, 1.2) * max(ego_speed, 6.0)), 0.0))
    return obstacles


def builtin_suite(seed: int = 2023, samples_per_scene: int = 8,
                  config: ProjectionConfig = ProjectionConfig()) -> list[SceneSpec]:
    """The suite used by ``python -m reference.compare`` without ``--scenes``."""
    rng = np.random.default_rng(seed)
    specs: list[SceneSpec] = []

    def add(name, lanes, ego, obstacles, v_des=20.0):
        scene = make_scene(lanes=lanes, ego=ego, obstacles=obstacles, v_des=v_des,
                           max_obstacles=config.problem.max_obstacles, name=name)
        reasons = infeasibility_reasons(scene, config)
        if reasons:
            raise AssertionError(f"built-in scene {name} is infeasible: {reasons}")
        beh = _behaviours(rng, lanes[0], lanes[1], v_des, samples_per_scene)
        specs.append(SceneSpec(name=name, scene=scene, behaviour=beh, v_des_given=True))

    for lanes in (2, 4):
        for density, count in TRAFFIC.items():
            for i in range(7):
                ego_lane = int(rng.integers(0, lanes))
                lower, upper, centres = _road(lanes, ego_lane)
                speed = float(rng.uniform(6.0, 14.0))
                ego = (speed, float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.5, 0.5)), 0.0)
                add(f"{lanes}-lane-{density}-{i:02d}", (lower, upper), ego,
                    _traffic(rng, centres, count, speed, config))
    lower, upper, centres = _road(4, 1)
    a, b = config.problem.ellipse_a, config.problem.ellipse_b
    add("adversarial-standing-start", (lower, upper), (0.0, 0.0, 0.0, 0.0),
        [(15.0, 0.0, 3.0, 0.0), (-12.0, 4.0, 8.0, 0.0)])
    add("adversarial-just-outside-ellipse", (lower, upper), (10.0, 0.0, 0.0, 0.0),
        [(1.02 * a, 0.0, 9.0, 0.0), (0.0, 1.05 * b, 10.0, 0.0)])
    add("adversarial-duplicate-obstacles", (lower, upper), (10.0, 0.0, 0.0, 0.0),
        [(20.0, 0.0, 8.0, 0.0), (20.0, 0.0, 8.0, 0.0), (20.0, 0.0, 8.0, 0.0)])
    add("adversarial-fast-from-behind", (lower, upper), (8.0, 0.0, 0.0, 0.0),
        [(-15.0, 0.0, 20.0, 0.0), (12.0, 4.0, 8.0, 0.0)])
    add("adversarial-cut-in", (lower, upper), (12.0, 0.0, 0.0, 0.0),
        [(10.0, 4.0, 11.0, -0.8), (30.0, 0.0, 10.0, 0.0)])
    add("adversarial-boxed-in", (lower, upper), (10.0, 0.0, 0.0, 0.0),
        [(10.0, 0.0, 10.0, 0.0), (-10.0, 0.0, 10.0, 0.0), (0.0, 4.0, 10.0, 0.0), (0.0, -4.0, 10.0, 0.0)])
    for i, (lanes, speed) in enumerate([(2, 5.0), (2, 15.0), (4, 10.0), (4, 25.0), (4, 29.0), (2, 0.0)]):
        lo, up, _ = _road(lanes, int(rng.integers(0, lanes)))
        add(f"obstacle-free-{i:02d}", (lo, up), (speed, 0.0, 0.0, 0.0), [], v_des=25.0)
    return specs
