"""The production projection on scenes taken from driving (docs/figures/random_scenes.json,
``python -m reference.driving_scenes --episodes 1 --seed 1000``), re-run and judged here.

docs/figures/compare_random.jsonl is compare's run on those scenes (command in
docs/convergence.md): it stores each sample's behavioural input. Here only the production
projection (``Planner.project``, float32, planner mode, restarts) is re-run on them and judged
by verify/judge.py with float32 bounds. Measured on the 2-core AMD EPYC host with AVX-512: 61 of
the 104 obstacle samples feasible (58.7 %), against the goal PRODUCTION_FEASIBLE (78 %) met on
the built-in suite. The floor leaves 5 samples of margin: on the suite, 9 of 32 infeasible samples
missed the float32 bound by less than 1.8x, so rounding on another CPU may move a few.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from diffproj.config import ProjectionConfig
from verify import judge as J
from verify import tolerances_reference as TOL

FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"
FEASIBLE_MEASURED = 61
OBSTACLE_SAMPLES = 104
MARGIN = 5


@pytest.fixture(scope="module")
def production_feasible() -> int:
    from diffproj.scene_json import load_scenes
    from reference.scoring import production_projection

    specs = {s.name: s for s in load_scenes(str(FIGURES / "random_scenes.json")).specs}
    cfg = ProjectionConfig()
    feasible = total = 0
    for line in (FIGURES / "compare_random.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if not rec.get("samples") or rec["obstacle_free"]:
            continue
        scene = specs[rec["scene"]].scene
        beh = np.asarray([s["behaviour"] for s in rec["samples"]], np.float64)
        xi, xs, _ = production_projection(scene, beh, cfg)
        for j in range(beh.shape[0]):
            total += 1
            feasible += bool(J.judge(xi[j], scene, cfg, dtype="float32",
                                     xi_star=np.asarray(xs[j], np.float64)).feasible)
    assert total == OBSTACLE_SAMPLES
    return feasible


@pytest.mark.slow  # 34 scenes, one production batch of 1000 each: about 1 min
def test_production_projection_on_driving_scenes_floor(production_feasible):
    assert production_feasible >= FEASIBLE_MEASURED - MARGIN


@pytest.mark.slow
@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="61 of 104 (58.7 %) feasible on scenes from driving, under the 78 % reached on the suite")
def test_production_projection_on_driving_scenes_goal(production_feasible):
    assert production_feasible >= TOL.PRODUCTION_FEASIBLE * OBSTACLE_SAMPLES
