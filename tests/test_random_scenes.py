"""The production projection on scenes taken from driving, re-run and judged here.

Three sets, each made by ``python -m reference.driving_scenes --episodes 1 --seed SEED``
(commands in docs/convergence.md). Two were compared by ``reference.compare --scenes``:
docs/figures/random_scenes.json (seed 1000, compare's run in compare_random.jsonl) and
docs/figures/random_scenes_seed2000.json (seed 2000, compare_random_seed2000.jsonl); each
stored run holds every sample's behavioural input. The third,
docs/figures/random_scenes_seed3000.json, was never compared: its inputs are drawn as compare
draws them (4 per scene, seed 0), and feasibility needs no reference. Here only the production
projection (``Planner.project``, float32, planner mode, restarts, the judged inputs in a grid
planning step's batch) is run on them at both presets and judged by verify/judge.py with float32
bounds. Measured on the 2-core AMD EPYC host with AVX2:
- seed 1000, 104 obstacle samples: paper preset (1000 x 100, penalties 500 / 500) 97 feasible
  (93.3 %), over the goal PRODUCTION_FEASIBLE (78 %: 82 of 104) set on the built-in suite; cpu
  preset (250 x 50) 70 (67.3 %), over its goal (56 %: 59 of 104); 4 of the 34 infeasible within
  1.8x of the float32 bound;
- seed 2000, 108 obstacle samples: paper preset 97 (89.8 %), over its goal (85 of 108); cpu preset 70 (64.8 %),
  over its goal (61 of 108);
- seed 3000, 108 obstacle samples: paper preset 88 (81.5 %), over its goal (85); cpu preset 40
  (37.0 %), under its goal (61): a strict xfail.
The floors leave 5 samples of margin, as many as rounding on another CPU may move.
"""

from pathlib import Path

import numpy as np
import pytest

from diffproj.config import ProjectionConfig
from verify import judge as J
from verify import tolerances_reference as TOL

FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"
# scene set -> (scene file, compare's stored run (None: inputs drawn), obstacle samples, feasible
# per preset measured)
SETS = {
    "seed1000": ("random_scenes.json", "compare_random.jsonl", 104, {"paper": 97, "cpu": 70}),
    "seed2000": ("random_scenes_seed2000.json", "compare_random_seed2000.jsonl", 108, {"paper": 97, "cpu": 70}),
    "seed3000": ("random_scenes_seed3000.json", None, 108, {"paper": 88, "cpu": 40}),
}
#: (set, preset) pairs whose goal is not met at the level measured
UNMET = {("seed3000", "cpu")}
MARGIN = 5


@pytest.fixture(scope="module", params=[(name, preset) for name in SETS for preset in ("paper", "cpu")],
                ids=lambda p: f"{p[0]}-{p[1]}")
def production_feasible(request) -> tuple[str, str, int]:
    from diffproj.scene_json import load_scenes
    from reference.scoring import drawn_inputs, production_projection, stored_inputs

    name, preset = request.param
    scenes_file, run_file, samples, _ = SETS[name]
    specs = {s.name: s for s in load_scenes(str(FIGURES / scenes_file)).specs}
    cfg = ProjectionConfig()
    feasible = total = 0
    if run_file is None:
        problems = drawn_inputs(specs.values())
    else:
        problems = [(scene, beh) for scene, beh, _ in stored_inputs(FIGURES / run_file, specs)]
    for scene, beh in problems:
        run = production_projection(scene, beh, cfg, preset)
        xi, xs = run.xi, run.xi_star
        for j in range(beh.shape[0]):
            total += 1
            feasible += bool(J.judge(xi[j], scene, cfg, dtype="float32",
                                     xi_star=np.asarray(xs[j], np.float64)).feasible)
    assert total == samples
    return name, preset, feasible


# 26, 27 and 27 obstacle scenes, one production batch each per preset: about 10 s per set and
# preset on 2 cores
def test_production_projection_on_driving_scenes_floor(production_feasible):
    name, preset, feasible = production_feasible
    assert feasible >= SETS[name][3][preset] - MARGIN


def test_production_projection_on_driving_scenes_goal(production_feasible, request):
    name, preset, feasible = production_feasible
    samples, measured = SETS[name][2], SETS[name][3]
    if (name, preset) in UNMET:
        request.applymarker(pytest.mark.xfail(
            strict=True, raises=AssertionError,
            reason=f"{preset} preset: {measured[preset]} of {samples} feasible on the {name} scenes from driving, "
                   f"under the {TOL.PRODUCTION_FEASIBLE[preset]:.0%} goal"))
    assert feasible >= TOL.PRODUCTION_FEASIBLE[preset] * samples
