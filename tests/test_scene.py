import json

import numpy as np
import pytest

from diffproj.feasibility import InfeasibleSceneError, check_feasible, infeasibility_reasons
from diffproj.learn.observation import from_observation, to_observation
from diffproj.scene import SceneError, make_scene
from diffproj.scene_json import (SceneSpec, builtin_scenes, dump_scenes, load_scenes, parse_scene_document,
                                 scene_from_json)

GOOD = {"name": "s", "lanes": {"lower": -7.0, "upper": 7.0}, "ego": {"vx": 10.0, "vy": 0.0},
        "obstacles": [{"x": 18.0, "y": 4.0, "vx": 11.0, "vy": 0.0}], "v_des": 20.0,
        "behaviour": [{"speeds": [12.0, 12.0, 14.0, 14.0], "offsets": [0.0, 0.0, 4.0, 4.0]}]}


def _with(**changes):
    obj = json.loads(json.dumps(GOOD))
    obj.update(changes)
    return obj


def test_parse_good_scene():
    spec = scene_from_json(GOOD)
    assert spec.name == "s" and spec.behaviour.shape == (1, 8)
    assert spec.scene.obstacles.shape == (10, 4) and spec.scene.mask.sum() == 1
    np.testing.assert_allclose(spec.behaviour[0], [12, 12, 14, 14, 0, 0, 4, 4])


@pytest.mark.parametrize("obj, words", [
    (_with(colour="red"), ["'s'", "colour"]),
    (_with(lanes={"lower": 3.0, "upper": -3.0}), ["'s'", "lanes", "lower < upper"]),
    (_with(lanes={"lower": 3.0, "upper": 3.0}), ["lanes"]),
    (_with(ego={"vx": float("nan"), "vy": 0.0}), ["ego.vx", "finite"]),
    (_with(ego={"vy": 0.0}), ["ego", "vx"]),
    (_with(obstacles=[{"x": 1.0, "y": 2.0, "vx": 3.0}]), ["obstacles[0]", "vy"]),
    (_with(obstacles=[{"x": 30.0 + i, "y": 0.0, "vx": 1.0, "vy": 0.0} for i in range(11)]), ["obstacles", "11"]),
    (_with(obstacles=[{"x": "far", "y": 0.0, "vx": 1.0, "vy": 0.0}]), ["obstacles[0].x", "number"]),
    (_with(behaviour=[{"speeds": [1.0, 2.0], "offsets": [0.0] * 4}]), ["behaviour[0]", "speeds"]),
    (_with(v_des=-1.0), ["v_des"]),
])
def test_bad_scene_errors_name_scene_and_field(obj, words):
    with pytest.raises(SceneError) as err:
        scene_from_json(obj)
    for w in words:
        assert w in str(err.value)


def test_one_bad_scene_does_not_lose_the_others(tmp_path):
    doc = {"scenes": [GOOD, _with(name="bad", lanes={"lower": 1.0, "upper": 0.0}), _with(name="t"), _with(name="t")]}
    res = parse_scene_document(doc, strict=False)
    assert [s.name for s in res.specs] == ["s", "t"]
    assert [e[0] for e in res.errors] == ["bad", "t"] and "duplicate" in res.errors[1][1]
    path = tmp_path / "x.json"
    path.write_text("{not json")
    with pytest.raises(SceneError, match="not valid JSON"):
        load_scenes(path)
    with pytest.raises(SceneError, match="unknown top-level"):
        parse_scene_document({"scenes": [], "extra": 1})


def test_json_round_trip(tmp_path):
    spec = scene_from_json(_with(ego={"vx": 10.0, "vy": 0.2, "ax": 0.5, "ay": -0.1}))
    path = tmp_path / "s.json"
    path.write_text(json.dumps(dump_scenes([spec])))
    back = load_scenes(path).specs[0]
    for a, b in zip(spec.scene, back.scene):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(spec.behaviour, back.behaviour)


def test_observation_round_trip_and_masking():
    scene = make_scene(lanes=(-3.0, 5.0), ego=(9.0, 0.5, 0.0, 0.0),
                       obstacles=[(12.0, 4.0, 11.0, 0.1), (-9.0, 0.0, 10.0, 0.0)])
    obs, mask = to_observation(scene)
    assert obs.shape == (55,) and mask.tolist() == [1, 1] + [0] * 8
    table = obs.reshape(11, 5)
    np.testing.assert_allclose(table[0, :4], [5.0, -3.0, 9.0, 0.5])
    np.testing.assert_allclose(table[2, :4], [-9.0, 0.0, 10.0, 0.0])
    assert np.all(table[3:] == 0.0)  # empty slots are zero, never a copy of a vehicle
    back = from_observation(obs, mask, v_des=float(scene.v_des))
    for a, b in zip(scene, back):
        np.testing.assert_allclose(a, b)
    with pytest.raises(SceneError, match="55"):
        from_observation(np.zeros(54))
    with pytest.raises(SceneError, match="NaN"):
        from_observation(np.full(55, np.nan))


def test_shapes_and_values_validated():
    with pytest.raises(SceneError, match="ego"):
        make_scene(lanes=(-1.0, 1.0), ego=(1.0, 2.0, 3.0))
    with pytest.raises(SceneError, match="NaN"):
        make_scene(lanes=(-1.0, 1.0), obstacles=[(np.inf, 0.0, 0.0, 0.0)])
    with pytest.raises(SceneError, match="more than"):
        make_scene(lanes=(-1.0, 1.0), obstacles=[(10.0 + i, 0, 0, 0) for i in range(4)], max_obstacles=3)


def test_infeasible_scenes_are_explained():
    scene = make_scene(lanes=(-3.0, 3.0), ego=(35.0, 0.0, 9.0, 0.0), obstacles=[(2.0, 0.5, 10.0, 0.0)])
    reasons = infeasibility_reasons(scene)
    assert len(reasons) == 3 and "v_max" in reasons[0] and "a_max" in reasons[1] and "obstacle 0" in reasons[2]
    with pytest.raises(InfeasibleSceneError, match="infeasible"):
        check_feasible(scene, name="crash")
    outside = make_scene(lanes=(1.0, 3.0))
    assert "lane" in infeasibility_reasons(outside)[0]


def test_builtin_scenes_are_valid_and_feasible():
    specs = builtin_scenes()
    names = [s.name for s in specs]
    assert len(set(names)) == len(names) >= 5
    assert any(s.scene.mask.sum() == 0 for s in specs)  # one obstacle-free
    assert {s.scene.lanes[1] - s.scene.lanes[0] for s in specs} >= {10.0, 14.0}
    for s in specs:
        assert infeasibility_reasons(s.scene) == [], s.name
    assert isinstance(specs[0], SceneSpec)
