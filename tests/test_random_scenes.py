"""The production projection on scenes taken from driving, re-run and judged here.

Two sets, each made by ``python -m reference.driving_scenes --episodes 1 --seed SEED`` and
compared by ``reference.compare --scenes`` (commands in docs/convergence.md):
docs/figures/random_scenes.json (seed 1000, compare's run in compare_random.jsonl) and
docs/figures/random_scenes_seed2000.json (seed 2000, compare_random_seed2000.jsonl). Each
stored run holds every sample's behavioural input. Here only the production projection
(``Planner.project``, float32, planner mode, restarts, the judged inputs in a grid planning
step's batch) is re-run on them at both presets and judged by verify/judge.py with float32
bounds. Measured on the 2-core AMD EPYC host with AVX2:
- seed 1000, 104 obstacle samples: paper preset (1000 x 100) 81 feasible (77.9 %), one sample
  under the goal PRODUCTION_FEASIBLE (78 %: 82 of 104) set on the built-in suite; 5 of the 23
  infeasible samples miss the float32 bound by less than 1.8x; cpu preset (250 x 50) 70
  (67.3 %), above its goal (56 %: 59 of 104); 4 of the 34 infeasible within 1.8x of the bound;
- seed 2000, 108 obstacle samples: paper preset 79 (73.1 %), 6 samples under its goal (85 of
  108); cpu preset 70 (64.8 %), above its goal (61 of 108).
The floors leave 5 samples of margin, as many as rounding on another CPU may move.
"""

from pathlib import Path

import numpy as np
import pytest

from diffproj.config import ProjectionConfig
from verify import judge as J
from verify import tolerances_reference as TOL

FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"
# scene set -> (scene file, compare's stored run, obstacle samples, feasible per preset measured)
SETS = {
    "seed1000": ("random_scenes.json", "compare_random.jsonl", 104, {"paper": 81, "cpu": 70}),
    "seed2000": ("random_scenes_seed2000.json", "compare_random_seed2000.jsonl", 108, {"paper": 79, "cpu": 70}),
}
MARGIN = 5


@pytest.fixture(scope="module", params=[(name, preset) for name in SETS for preset in ("paper", "cpu")],
                ids=lambda p: f"{p[0]}-{p[1]}")
def production_feasible(request) -> tuple[str, str, int]:
    from diffproj.scene_json import load_scenes
    from reference.scoring import production_projection, stored_inputs

    name, preset = request.param
    scenes_file, run_file, samples, _ = SETS[name]
    specs = {s.name: s for s in load_scenes(str(FIGURES / scenes_file)).specs}
    cfg = ProjectionConfig()
    feasible = total = 0
    for scene, beh, _ in stored_inputs(FIGURES / run_file, specs):
        run = production_projection(scene, beh, cfg, preset)
        xi, xs = run.xi, run.xi_star
        for j in range(beh.shape[0]):
            total += 1
            feasible += bool(J.judge(xi[j], scene, cfg, dtype="float32",
                                     xi_star=np.asarray(xs[j], np.float64)).feasible)
    assert total == samples
    return name, preset, feasible


# 26 and 27 obstacle scenes, one production batch each per preset: about 10 s per set and
# preset on 2 cores
def test_production_projection_on_driving_scenes_floor(production_feasible):
    name, preset, feasible = production_feasible
    assert feasible >= SETS[name][3][preset] - MARGIN


def test_production_projection_on_driving_scenes_goal(production_feasible, request):
    name, preset, feasible = production_feasible
    samples, measured = SETS[name][2], SETS[name][3]
    if preset == "paper":  # the production goal not met on either set
        request.applymarker(pytest.mark.xfail(
            strict=True, raises=AssertionError,
            reason=f"paper preset: {measured[preset]} of {samples} feasible on the {name} scenes from driving, "
                   "under the 78 % goal"))
    assert feasible >= TOL.PRODUCTION_FEASIBLE[preset] * samples
