"""The production projection on scenes taken from driving (docs/figures/random_scenes.json,
``python -m reference.driving_scenes --episodes 1 --seed 1000``), re-run and judged here.

docs/figures/compare_random.jsonl is compare's run on those scenes (command in
docs/convergence.md): it stores each sample's behavioural input. Here only the production
projection (``Planner.project``, float32, planner mode, restarts, the judged inputs in a grid
planning step's batch) is re-run on them at both presets and judged by verify/judge.py with
float32 bounds. Measured on the 2-core AMD EPYC host with AVX2, of the 104 obstacle samples:
- paper preset (1000 x 100): 81 feasible (77.9 %), one sample under the goal
  PRODUCTION_FEASIBLE (78 %: 82 of 104) set on the built-in suite; 5 of the 23 infeasible
  samples miss the float32 bound by less than 1.8x;
- cpu preset (250 x 50): 70 feasible (67.3 %), above its goal (56 %: 59 of 104); 4 of the 34
  infeasible within 1.8x of the bound.
The floors leave 5 samples of margin, as many as rounding on another CPU may move.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from diffproj.config import ProjectionConfig
from verify import judge as J
from verify import tolerances_reference as TOL

FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"
FEASIBLE_MEASURED = {"paper": 81, "cpu": 70}
OBSTACLE_SAMPLES = 104
MARGIN = 5


@pytest.fixture(scope="module", params=["paper", "cpu"])
def production_feasible(request) -> tuple[str, int]:
    from diffproj.scene_json import load_scenes
    from reference.scoring import production_projection

    preset = request.param
    specs = {s.name: s for s in load_scenes(str(FIGURES / "random_scenes.json")).specs}
    cfg = ProjectionConfig()
    feasible = total = 0
    for line in (FIGURES / "compare_random.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if not rec.get("samples") or rec["obstacle_free"]:
            continue
        scene = specs[rec["scene"]].scene
        beh = np.asarray([s["behaviour"] for s in rec["samples"]], np.float64)
        run = production_projection(scene, beh, cfg, preset)
        xi, xs = run.xi, run.xi_star
        for j in range(beh.shape[0]):
            total += 1
            feasible += bool(J.judge(xi[j], scene, cfg, dtype="float32",
                                     xi_star=np.asarray(xs[j], np.float64)).feasible)
    assert total == OBSTACLE_SAMPLES
    return preset, feasible


# 26 obstacle scenes, one production batch each per preset: about 10 s on 2 cores
def test_production_projection_on_driving_scenes_floor(production_feasible):
    preset, feasible = production_feasible
    assert feasible >= FEASIBLE_MEASURED[preset] - MARGIN


def test_production_projection_on_driving_scenes_goal(production_feasible, request):
    preset, feasible = production_feasible
    if preset == "paper":  # the one production goal not met on these scenes
        request.applymarker(pytest.mark.xfail(
            strict=True, raises=AssertionError,
            reason="paper preset: 81 of 104 (77.9 %) feasible on scenes from driving, under the 78 % goal"))
    assert feasible >= TOL.PRODUCTION_FEASIBLE[preset] * OBSTACLE_SAMPLES
