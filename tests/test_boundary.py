"""The command-line boundary of ``diffproj plan`` and ``python -m reference.compare``:
exit codes (0 ok, 1 a criterion failed, 2 bad input or nothing to do, 3 a bug), one error
line per bad input naming file / scene / field, strict streamed JSON, flag ranges."""

from __future__ import annotations

import json

import numpy as np
import pytest

from diffproj import cli
from diffproj.commands import plan as plan_command
from diffproj.io import JsonlWriter, OutputPathError, atomic_write_json, summary_path
from reference import compare

GOOD = {"name": "s", "lanes": {"lower": -3.0, "upper": 3.0}, "ego": {"vx": 10.0, "vy": 0.0},
        "obstacles": [{"x": 30.0, "y": 0.0, "vx": 8.0, "vy": 0.0}],
        "behaviour": [{"speeds": [10.0] * 4, "offsets": [0.0] * 4}]}
FREE = {"name": "free", "lanes": {"lower": -3.0, "upper": 3.0}, "ego": {"vx": 10.0, "vy": 0.0},
        "behaviour": [{"speeds": [10.0] * 4, "offsets": [0.0] * 4}]}
ON_EGO = {"name": "crash", "lanes": {"lower": -3.0, "upper": 3.0}, "ego": {"vx": 10.0, "vy": 0.0},
          "obstacles": [{"x": 40.0, "y": 0.0, "vx": 8.0, "vy": 0.0}, {"x": 2.0, "y": 0.0, "vx": 10.0, "vy": 0.0}],
          "behaviour": [{"speeds": [10.0] * 4, "offsets": [0.0] * 4}]}


def _with(**changes):
    out = json.loads(json.dumps(GOOD))
    out.update(changes)
    return out


def _write(tmp_path, scenes, name="scenes.json"):
    path = tmp_path / name
    path.write_text(json.dumps({"scenes": scenes}))
    return str(path)


def _plan(argv, capsys):
    rc = cli.main(["plan", "--quiet", "--iterations", "5", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _compare(argv, capsys):
    rc = compare.main(["--quiet", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _error_lines(err):
    return [line for line in err.splitlines() if line.startswith("error") or ": error:" in line]


# ------------------------------------------------------------------ unreadable files, both tools
def _bad_files(tmp_path):
    files = {}
    latin = tmp_path / "latin1.json"
    latin.write_bytes(json.dumps({"scenes": [_with(name="caf\u00e9")]}, ensure_ascii=False).encode("latin-1"))
    files["latin1"] = (latin, "UTF-8")
    utf16 = tmp_path / "utf16.json"
    utf16.write_bytes(json.dumps({"scenes": [GOOD]}).encode("utf-16"))
    files["utf16"] = (utf16, "UTF-16")
    binary = tmp_path / "binary.json"
    binary.write_bytes(bytes(range(256)) * 4)
    files["binary"] = (binary, "binary")
    files["directory"] = (tmp_path, "directory")
    digits = tmp_path / "digits.json"
    digits.write_text('{"scenes": [' + json.dumps(GOOD).replace('"vx": 10.0', '"vx": 1' + "0" * 399, 1) + "]}")
    files["400-digit"] = (digits, "ego.vx")
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    files["deep"] = (deep, "nested too deeply")
    files["missing"] = (tmp_path / "nope.json", "does not exist")
    return files


@pytest.mark.parametrize("kind", ["latin1", "utf16", "binary", "directory", "400-digit", "deep", "missing"])
def test_unreadable_scene_files_give_one_line_and_exit_2(tmp_path, capsys, kind):
    path, word = _bad_files(tmp_path)[kind]
    for run in (_plan, _compare):
        rc, out, err = run(["--scenes", str(path)], capsys)
        assert rc == 2, (kind, run.__name__, err)
        assert "Traceback" not in err, err
        hits = [ln for ln in _error_lines(err) if word in ln]  # a field error adds "nothing to plan"
        assert len(hits) == 1 and str(path) in hits[0], err
        assert "docs/scene-format.md" in hits[0]


@pytest.mark.parametrize("scene, field", [
    (_with(ego={"vx": 1e12, "vy": 0.0}), "ego.vx"),
    (_with(ego={"vx": -3.0, "vy": 0.0}), "ego.vx"),
    (_with(behaviour=[{"speeds": [1e12] * 4, "offsets": [0.0] * 4}]), "speeds[0]"),
    (_with(behaviour=[{"speeds": [-5.0] * 4, "offsets": [0.0] * 4}]), "speeds[0]"),
    (_with(behaviour=[{"speeds": [10.0] * 4, "offsets": [1e12] * 4}]), "offsets[0]"),
    (_with(lanes={"lower": -1e20, "upper": 1e20}), "lanes.lower"),
    (_with(obstacles=[{"x": 1e12, "y": 0.0, "vx": 1.0, "vy": 0.0}]), "obstacles[0].x"),
    (_with(v_des=1e5), "v_des"),
])
def test_out_of_range_fields_are_refused(tmp_path, capsys, scene, field):
    path = _write(tmp_path, [scene])
    rc, out, err = _plan(["--scenes", path], capsys)
    assert rc == 2
    lines = [ln for ln in _error_lines(err) if "skipped scene" in ln]
    assert len(lines) == 1 and field in lines[0] and "'s'" in lines[0] and path in lines[0], err
    assert "nothing to plan" in err


def test_empty_or_all_invalid_is_nothing_to_do(tmp_path, capsys):
    empty = _write(tmp_path, [], "empty.json")
    invalid = _write(tmp_path, [_with(name="a", lanes={"lower": 1.0, "upper": 0.0}), _with(name="b", ego={})],
                     "invalid.json")
    for run in (_plan, _compare):
        for path in (empty, invalid):
            rc, out, err = run(["--scenes", path], capsys)
            assert rc == 2, (run.__name__, path, err)
            assert "nothing to" in err and "all criteria met" not in out
    rc, out, err = _compare(["--scenes", invalid], capsys)
    assert "skipped scene a" in err and "skipped scene b" in err


def test_compare_skip_past_the_suite_is_nothing_to_compare(capsys):
    rc, out, err = _compare(["--skip", "54"], capsys)
    assert rc == 2 and "nothing to compare" in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("argv, word", [
    (["--iterations", "-5"], "--iterations"), (["--iterations", "0"], "--iterations"),
    (["--samples", "0"], "--samples"), (["--samples", "-1"], "--samples"),
    (["--max-wall-time", "-1"], "--max-wall-time"), (["--max-wall-time", "0"], "--max-wall-time"),
    (["--max-wall-time", "nan"], "--max-wall-time"), (["--ipopt-max-iter", "0"], "--ipopt-max-iter"),
    (["--limit", "0"], "--limit"), (["--skip", "-1"], "--skip"),
])
def test_compare_flag_ranges(capsys, argv, word):
    with pytest.raises(SystemExit) as exc:
        compare.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and word in err, err


def test_compare_bad_solver_returns_2(capsys):
    for spec in ("nosuch", "nosuch_mod:f", "json:nosuch"):
        rc, out, err = _compare(["--solver", spec], capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and spec in err


@pytest.mark.parametrize("argv", [["--batch", "0"], ["--batch", "-3"], ["--iterations", "0"]])
def test_plan_flag_ranges(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        cli.main(["plan", *argv])
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_plan_batch_is_bounded_by_memory(capsys):
    with pytest.raises(SystemExit) as exc:  # beyond the flag's bound (the cap in float32)
        cli.main(["plan", "--batch", "300000"])
    assert exc.value.code == 2 and "cap" in capsys.readouterr().err
    rc, out, err = _plan(["--batch", "51622", "--dtype", "float64"], capsys)  # within it, over the cap in float64
    assert rc == 2 and "cap" in err and "--batch 51622" in err and len(err.strip().splitlines()) == 1
    assert plan_command.plan_memory_bytes(1000, "float32") < plan_command.PLAN_MEMORY_CAP_BYTES


def test_json_to_a_directory_or_unwritable_path_fails_before_solving(tmp_path, capsys, monkeypatch):
    path = _write(tmp_path, [GOOD])
    blocker = tmp_path / "file"
    blocker.write_text("x")

    def boom(*a, **k):
        raise AssertionError("solving started")

    monkeypatch.setattr(plan_command, "_plan_scenes", boom)
    monkeypatch.setattr(compare, "compare_scene", boom)
    for target in (str(tmp_path), str(blocker / "out.jsonl"), str(tmp_path / "missing" / "out.jsonl")):
        for run in (_plan, _compare):
            rc, out, err = run(["--scenes", path, "--json", target], capsys)
            assert rc == 2, (target, err)
            assert len(err.strip().splitlines()) == 1 and "--json" in err


# ------------------------------------------------------------------ plan behaviour
def test_plan_streams_strict_json_lines_and_a_summary(tmp_path, capsys):
    scenes = [_with(name=f"s{i}") for i in range(3)]
    out_path = tmp_path / "plan.jsonl"
    rc, out, err = _plan(["--scenes", _write(tmp_path, scenes), "--json", str(out_path)], capsys)
    assert rc == 0, err
    lines = out_path.read_text().splitlines()
    assert [json.loads(ln)["scene"] for ln in lines] == ["s0", "s1", "s2"]
    summary = json.loads(summary_path(out_path).read_text())
    assert summary["counts"]["ok"] == 3 and summary["exit_status"] == 0


def test_plan_polish_records_a_kkt_refinement(tmp_path, capsys):
    """--polish refines the chosen trajectory; on a feasible scene in float64 it ends at a
    feasible point whose objective is no higher than the ADMM choice's."""
    out_path = tmp_path / "plan.jsonl"
    rc, out, err = _plan(["--scenes", _write(tmp_path, [_with(name="s0")]), "--json", str(out_path),
                          "--polish", "--dtype", "float64", "--iterations", "200", "--batch", "20"], capsys)
    assert rc == 0, err
    rec = json.loads(out_path.read_text().splitlines()[0])
    pol = rec["polished"]
    assert pol["feasible"] and pol["residual"]["total"] <= 1e-3
    assert pol["objective"] <= pol["objective_before"] * (1 + 1e-9)
    assert len(pol["xi"]) == 22 and "polished choice" in out


def test_infeasible_start_is_planned_and_reported(tmp_path, capsys):
    path = _write(tmp_path, [ON_EGO])
    out_path = tmp_path / "p.jsonl"
    rc, out, err = _plan(["--scenes", path, "--json", str(out_path)], capsys)
    assert rc == 0, err
    rec = json.loads(out_path.read_text().splitlines()[0])
    assert rec["status"] == "infeasible_start"
    assert [c.get("obstacle") for c in rec["infeasible_start"]] == [1]
    assert np.isfinite(rec["chosen_residual"]["total"])
    assert "infeasible_start" in out and "obstacle 1" in out
    rc, out, err = _plan(["--scenes", path, "--strict"], capsys)
    assert rc == 1 and "--strict" in err


def _nan_residuals(monkeypatch):
    from diffproj.planner import Planner

    original = Planner.plan

    def plan(self, *args, **kwargs):
        res = original(self, *args, **kwargs)
        history = type(res.history)(*(h * np.nan for h in res.history))
        return res._replace(history=history)

    monkeypatch.setattr(Planner, "plan", plan)


def test_plan_checks_residuals_for_finiteness_and_keeps_going(tmp_path, capsys, monkeypatch):
    _nan_residuals(monkeypatch)
    out_path = tmp_path / "p.jsonl"
    rc, out, err = _plan(["--scenes", _write(tmp_path, [GOOD, _with(name="t")]), "--json", str(out_path)], capsys)
    assert rc == 1 and "non-finite" in err
    recs = [json.loads(ln) for ln in out_path.read_text().splitlines()]  # strict JSON: NaN -> null
    assert [r["status"] for r in recs] == ["non_finite", "non_finite"]
    assert recs[0]["chosen_residual"]["total"] is None


def test_plan_bug_exits_3_with_traceback_and_keeps_earlier_records(tmp_path, capsys, monkeypatch):
    from diffproj.planner import Planner

    original = Planner.plan

    def plan(self, scene, behaviours, *args, name="scene", **kwargs):
        if name == "t":
            raise ValueError("operands could not be broadcast together")  # a bug, not bad input
        return original(self, scene, behaviours, *args, name=name, **kwargs)

    monkeypatch.setattr(Planner, "plan", plan)
    out_path = tmp_path / "p.jsonl"
    rc, out, err = _plan(["--scenes", _write(tmp_path, [GOOD, _with(name="t")]), "--json", str(out_path)], capsys)
    assert rc == 3 and "Traceback" in err and "broadcast" in err
    assert not out_path.exists()  # OUT is only replaced by a finished run
    (partial,) = tmp_path.glob(".p.jsonl.*.partial")  # the records so far, named on stderr
    assert str(partial) in err
    assert [json.loads(ln)["scene"] for ln in partial.read_text().splitlines()] == ["s"]


# ------------------------------------------------------------------ compare behaviour
def broken_solver(xi_star, scene, iterations, config):
    raise ValueError("operands could not be broadcast together with shapes (3,) (4,)")


def identity_solver(xi_star, scene, iterations, config):
    from reference.solvers import residual_of

    return np.asarray(xi_star, np.float64), residual_of(np.asarray(xi_star, np.float64), scene, config)


def test_compare_bug_is_exit_3_not_skipped(tmp_path, capsys):
    rc, out, err = _compare(["--scenes", _write(tmp_path, [GOOD]), "--solver", f"{__name__}:broken_solver",
                             "--iterations", "5"], capsys)
    assert rc == 3 and "Traceback" in err and "broadcast" in err and "skipped" not in err


def test_compare_ipopt_solving_nothing_fails(tmp_path, capsys):
    out_path = tmp_path / "c.jsonl"
    # (the solver under test does not matter here: the ADMM alone, which compiles fastest)
    rc, out, err = _compare(["--scenes", _write(tmp_path, [GOOD]), "--iterations", "5", "--max-wall-time", "1e-6",
                             "--solver", "diffproj", "--json", str(out_path)], capsys)
    assert rc == 1
    assert "no reference for any of the 1 obstacle samples" in out
    text = summary_path(out_path).read_text()
    summary = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
    assert summary["references"]["with_reference"] == 0 and set(summary["references"]["verdicts"]) == {"time_limit"}
    rec = json.loads(out_path.read_text().splitlines()[0], parse_constant=lambda c: pytest.fail(c))
    assert {a["verdict"] for a in rec["samples"][0]["reference"]["attempts"]} == {"time_limit"}


def test_compare_infeasible_start_is_listed_not_passed(tmp_path, capsys):
    rc, out, err = _compare(["--scenes", _write(tmp_path, [ON_EGO]), "--iterations", "5", "--solver", "diffproj"],
                            capsys)
    assert rc == 2 and "infeasible at t = 0" in out and "crash" in out and "all criteria met" not in out
    assert "nothing compared" in err


def test_compare_plugin_and_criteria(tmp_path, capsys):
    # a feasible QP output on an obstacle-free scene: the identity is the exact projection
    path = _write(tmp_path, [FREE])
    rc, out, err = _compare(["--scenes", path, "--solver", f"{__name__}:identity_solver"], capsys)
    assert rc == 0, out + err
    assert "all criteria met" in out and f"{__name__}:identity_solver" in out
    # with an obstacle in the way, the identity does not converge: the headline fails
    blocked = _with(lanes={"lower": -7.0, "upper": 7.0}, obstacles=[{"x": 40.0, "y": 0.0, "vx": 5.0, "vy": 0.0}])
    rc, out, err = _compare(["--scenes", _write(tmp_path, [blocked], "b.json"), "--solver",
                             f"{__name__}:identity_solver"], capsys)
    assert rc == 1 and "0 of 1 obstacle samples with a reference (0.0 %) converged" in out


def test_summary_criteria_use_the_shared_constants(monkeypatch):
    from verify import tolerances_reference as T

    def sample(ratio, converged, move, index=0):
        attempt = {"label": "xi_star", "accepted": True, "retry": False, "verdict": "solved", "violation": 0.0}
        return {"index": index, "reference_objective": 1.0, "converged": converged, "objective_ratio": ratio,
                "within": converged and ratio <= T.IPOPT_OBJECTIVE_RATIO, "distance": 0.0, "better": False,
                "judge": {"violation": 0.0 if converged else 0.5, "equality": 0.0}, "reported_residual": 0.0,
                "reference": {"attempts": [attempt], "source": "xi_star", "solves": 1, "accepted": 1, "time_s": 0.1},
                "ipopt_warm": {"accepted": True, "verdict": "solved", "move": move, "below_reference": False}}

    rec = {"infeasible_start": None, "obstacle_free": False, "jax_qp_time_s": 1e-5, "jax_projection_time_s": 1e-4,
           "tables": ["solver"], "failures": [], "samples": [sample(1.0, True, 0.0, i) for i in range(9)] + [sample(2.0, False, 0.5, 9)]}
    s = compare.summarise({"a": rec})
    assert s["solver_table"]["fraction_passing"] == pytest.approx(0.9) and not s["failing"]
    assert s["solver_table"]["objective_ratio"]["max"] == 1.0  # over converged answers only
    monkeypatch.setattr(T, "IPOPT_PASS_FRACTION", 0.95)
    assert "(all scenes)" in compare.summarise({"a": rec})["failing"]


# ------------------------------------------------------------------ io helpers
def test_strict_json_and_jsonl_writer(tmp_path):
    path = tmp_path / "x.json"
    atomic_write_json(path, {"a": float("nan"), "b": [np.float32(np.inf), np.int64(3)], "c": np.array([1.0, np.nan])})
    assert json.loads(path.read_text()) == {"a": None, "b": [None, 3], "c": [1.0, None]}
    with pytest.raises(OutputPathError, match="directory"):
        JsonlWriter(tmp_path)
    (tmp_path / "r.jsonl").write_text("earlier run\n")
    w = JsonlWriter(tmp_path / "r.jsonl")
    for i in range(3):
        w.append({"i": i, "v": float("inf")})
    (partial,) = tmp_path.glob(".r.jsonl.*.partial")
    assert len(partial.read_text().splitlines()) == 3  # on disk before finish, next to OUT
    assert (tmp_path / "r.jsonl").read_text() == "earlier run\n"
    w.finish({"done": True})
    assert json.loads((tmp_path / "r.jsonl.summary.json").read_text()) == {"done": True}
    assert len((tmp_path / "r.jsonl").read_text().splitlines()) == 3 and not partial.exists()


@pytest.mark.parametrize("command", [["bench", "--planner", "idm"], ["render", "--planner", "idm"]])
def test_negative_seed_is_one_line_exit_2(command, capsys):
    """bench/render --seed -5: a one-line argparse error (exit 2), not a traceback."""
    from diffproj.cli import main

    with pytest.raises(SystemExit) as exc:
        main(command + ["--seed", "-5"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "seed must be in [0, 2^32 - 1], got -5" in err[0]
