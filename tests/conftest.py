"""Strict test set-up: warnings are errors (pyproject), float64 on request via fixture,
and the Hypothesis profile, which follows the marker expression:

ci            derandomized: the same examples on every run and machine (the default run,
              ``-m 'not slow and not verification'``)
dev           random examples, Hypothesis' database on, for exploring locally
verification  at least 2000 examples per property: chosen whenever ``-m`` selects tests
              marked ``verification`` or ``slow`` (``pytest -m verification``)

HYPOTHESIS_PROFILE=NAME overrides the choice.
"""

from __future__ import annotations

import os

import diffproj
from hypothesis import HealthCheck, settings

diffproj.configure_cpu()  # the CLI's XLA settings and host-device split, before any computation

_COMMON = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("ci", derandomize=True, database=None, print_blob=True, **_COMMON)
settings.register_profile("dev", derandomize=False, **_COMMON)
settings.register_profile("verification", derandomize=False, max_examples=2000, **_COMMON)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def hypothesis_profile(markexpr: str, environ=os.environ) -> str:
    """The profile for a ``-m`` expression: HYPOTHESIS_PROFILE if set, else "verification"
    when the expression selects a test marked only ``verification`` or only ``slow``, else "ci"."""
    if environ.get("HYPOTHESIS_PROFILE"):
        return environ["HYPOTHESIS_PROFILE"]
    if not markexpr:
        return "ci"
    from _pytest.mark.expression import Expression

    expr = Expression.compile(markexpr)
    selects = any(expr.evaluate(lambda name, m=marker: name == m) for marker in ("verification", "slow"))
    return "verification" if selects else "ci"


def pytest_configure(config):
    # before collection: the test modules read the profile's example counts at import
    settings.load_profile(hypothesis_profile(config.getoption("markexpr") or ""))

import jax
import numpy as np
import pytest

from diffproj.scene import make_scene


@pytest.fixture
def x64():
    """Enable float64 for the duration of one test."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(autouse=True)
def _restore_x64():
    """A test that switches JAX's x64 mode for good (``--dtype float64`` on the command line
    does) leaves the next test in the mode it found."""
    old = jax.config.jax_enable_x64
    yield
    jax.config.update("jax_enable_x64", old)


@pytest.fixture(autouse=True)
def _x64_for_verification(request):
    """Verification tests always run with float64 available."""
    if request.node.get_closest_marker("verification") is not None:
        with jax.enable_x64(True):
            yield
    else:
        yield


@pytest.fixture
def bench_refusal(tmp_path, capsys):
    """check(argv, message): ``diffproj bench ARGV`` (one episode, into a fresh directory) exits 2
    with one line on stderr that contains ``message``, and writes no episode."""
    def check(argv, message):
        from diffproj.cli import main

        with pytest.raises(SystemExit) as exc:
            raise SystemExit(main(["bench", *argv, "--episodes", "1", "--out", str(tmp_path / "run"), "--quiet"]))
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
        assert not (tmp_path / "run" / "episodes.jsonl").exists()

    return check


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def dense_scene():
    return make_scene(lanes=(-7.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0), obstacles=[
        (14.0, 0.0, 10.5, 0.0), (-12.0, 0.0, 11.0, 0.0), (6.0, 4.0, 11.0, 0.0),
        (24.0, 4.0, 10.7, 0.0), (-8.0, -4.0, 11.5, 0.0), (18.0, -4.0, 10.9, 0.0),
    ])


@pytest.fixture
def easy_scene():
    """Feasible scene where the projection converges: one slow car ahead, one beside."""
    return make_scene(lanes=(-3.0, 7.0), ego=(10.0, 0.0, 0.0, 0.0),
                      obstacles=[(25.0, 0.0, 8.0, 0.0), (-20.0, 4.0, 11.0, 0.0)])


@pytest.fixture
def free_scene():
    return make_scene(lanes=(-7.0, 7.0), ego=(15.0, 0.0, 0.0, 0.0))


def random_behaviours(rng, batch, lanes=(-3.0, 3.0), speeds=(5.0, 25.0)):
    v = rng.uniform(*speeds, size=(batch, 4))
    y = rng.uniform(*lanes, size=(batch, 4))
    return np.concatenate([v, y], axis=1)
