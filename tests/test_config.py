import pytest

from diffproj.config import BasisConfig, PlannerConfig, ProjectionConfig, SelectionConfig


@pytest.mark.parametrize("cls, field, value", [
    (ProjectionConfig, "v_max", -1.0),
    (ProjectionConfig, "rho_obstacle", 0.0),
    (ProjectionConfig, "ellipse_a", float("nan")),
    (ProjectionConfig, "iterations", -3),
    (ProjectionConfig, "v_min", 40.0),
    (BasisConfig, "horizon", 0.0),
    (BasisConfig, "degree", 2),
    (SelectionConfig, "top_k", 0),
])
def test_bad_values_name_the_field(cls, field, value):
    with pytest.raises(ValueError, match=field):
        cls(**{field: value})


def test_unknown_keys_are_rejected():
    with pytest.raises(ValueError, match="rho_obstcle"):
        ProjectionConfig.from_dict({"rho_obstcle": 10.0})
    with pytest.raises(ValueError, match="projektion"):
        PlannerConfig.from_dict({"projektion": {}})


def test_round_trip_and_units():
    cfg = PlannerConfig.from_dict({"projection": {"iterations": 7}, "basis": {"horizon": 10.0}})
    assert cfg.projection.iterations == 7 and cfg.basis.horizon == 10.0
    assert ProjectionConfig.units()["v_max"] == "m/s"
    assert all(u for u in ProjectionConfig.units().values())
    assert hash(cfg) == hash(PlannerConfig.from_dict(cfg.to_dict()))
