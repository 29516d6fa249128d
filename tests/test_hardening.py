"""Run directories, results files and size bounds at the command-line boundary.

* A bench / collect / train directory is locked while a run works in it; a second run stops
  with one line naming the holder (exit 2).
* bench refuses records it cannot vouch for (other settings, no run.json, seeds outside
  run.json's range) and rebuilds its summaries on every run; a damaged run.json is named.
* collect checks every shard against its manifest (size, SHA-256) on resume and collects a
  truncated or foreign shard again; train refuses a damaged checkpoint, naming it.
* --iterations, --batch, --samples, --episodes (and train's --unroll, --detached, --batch-size, --steps)
  have the upper bounds of diffproj/argtypes.py in every command: one line, exit 2.
* Exit codes: a solver plug-in that calls sys.exit is exit 3 and named; a malformed --solver,
  a bench --out that is a file, --max-retries -1: exit 2, one line; a results write that
  fails (a full disk) is one line, exit 3, and keeps the previous results.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from diffproj import argtypes, cli
from diffproj.commands import plan as plan_command
from diffproj.bench.records import append_record, read_records
from diffproj.bench.runner import RunDirectoryError, jobs_for, run_bench
from diffproj.io import RunLock, RunLockedError, summary_path
from diffproj.sim.config import Preset, SimConfig
from diffproj.sim.settings import BenchSettings
from reference import compare

ROOT = Path(__file__).resolve().parent.parent
TINY = Preset(name="test", sim=SimConfig(duration=0.6, simulation_frequency=10, policy_frequency=5),
              batch=16, iterations=5, mppi_iterations=3, episodes=2)
# a real bench run kept as small as the CLI allows: idm drives (no projection), 2 steps
BENCH = ["bench", "--planner", "idm", "--density", "1.5", "--duration", "0.4", "--batch", "8", "--iterations", "2",
         "--quiet"]
GOOD = {"name": "s", "lanes": {"lower": -3.0, "upper": 3.0}, "ego": {"vx": 10.0, "vy": 0.0},
        "obstacles": [{"x": 30.0, "y": 0.0, "vx": 8.0, "vy": 0.0}],
        "behaviour": [{"speeds": [10.0] * 4, "offsets": [0.0] * 4}]}


def _main(argv, capsys):
    rc = cli.main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def _argparse_refuses(main, argv, capsys, *words):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words), err
    return err[0]


def _one_error_line(err, *words):
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert "Traceback" not in err, err
    assert len(lines) == 1 and lines[0].startswith("error:") and all(w in lines[0] for w in words), err
    return lines[0]


def _fake_record(settings, planner, seed, lanes=4, density=1.5):
    return {"planner": planner, "lanes": lanes, "density": density, "seed": seed, "collided": False,
            "off_road": False, "mean_speed": 10.0 + seed, "timing": {"plan_ms": [1.0]},
            "settings_id": settings.fingerprint()}


def _fake_executor(job, settings):
    return _fake_record(settings, job.planner, job.seed, job.lanes, job.density)


# ------------------------------------------------------------------ locks
def test_a_second_bench_into_a_locked_directory_exits_2_naming_the_holder(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    with RunLock(out):
        rc, _, err = _main(BENCH + ["--episodes", "1", "--out", str(out)], capsys)
    assert rc == 2
    line = _one_error_line(err, "in use by another run", f"pid {os.getpid()}", str(out))
    assert "wait for it to finish or use another --out" in line
    assert not (out / "episodes.jsonl").exists()
    with RunLock(out):  # the lock was released: a later run takes it
        pass


def test_two_bench_processes_cannot_share_a_directory(tmp_path):
    """Two `diffproj bench` into one --out at once. The first holds the lock
    (here this test process); the second, a real process, exits 2 and names the first."""
    out = tmp_path / "run"
    out.mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with RunLock(out):
        done = subprocess.run([sys.executable, "-m", "diffproj", *BENCH, "--episodes", "3", "--out", str(out)],
                              capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert done.returncode == 2, done.stderr
    _one_error_line(done.stderr, f"pid {os.getpid()}", "in use by another run")
    assert read_records(out / "episodes.jsonl") == []


def test_the_lock_names_its_holder_and_is_free_after_the_holder_exits(tmp_path):
    lock = RunLock(tmp_path).acquire()
    info = json.loads((tmp_path / ".lock").read_text())
    assert info["pid"] == os.getpid() and info["host"] and "command" in info
    with pytest.raises(RunLockedError, match=f"pid {os.getpid()}"):
        RunLock(tmp_path).acquire()
    lock.release()
    RunLock(tmp_path).acquire().release()
    # a process that dies holding the lock leaves the file, but not the lock
    code = ("import fcntl, os, sys; fh = open(os.path.join(sys.argv[1], '.lock'), 'w'); "
            "fcntl.flock(fh, fcntl.LOCK_EX); fh.write('{}'); fh.flush(); os._exit(9)")
    assert subprocess.run([sys.executable, "-c", code, str(tmp_path)], timeout=60).returncode == 9
    RunLock(tmp_path).acquire().release()


def test_train_and_collect_take_the_lock_before_any_work(tmp_path):
    from diffproj.learn.collect import collect
    from diffproj.learn.train import TrainConfig, train
    from diffproj.sim.settings import planner_config

    (tmp_path / "t").mkdir()
    with RunLock(tmp_path / "t"):
        with pytest.raises(RunLockedError, match="in use by another run"):
            train(tmp_path / "no-data", tmp_path / "t", TrainConfig(), planner_config(BenchSettings(TINY), 4, 1.5))
    (tmp_path / "c").mkdir()
    with RunLock(tmp_path / "c", ".lock-lanes4-d1.50"):
        with pytest.raises(RunLockedError, match="lanes4-d1.50"):
            collect(tmp_path / "c", BenchSettings(TINY), lanes=[4], densities=[1.5], episodes=1, seed=0)
    assert not (tmp_path / "c" / "manifest.json").exists()


# ------------------------------------------------------------------ bench records and run.json
def test_records_of_other_settings_or_without_run_json_are_refused(tmp_path):
    settings, other = BenchSettings(TINY, iterations=10), BenchSettings(TINY, iterations=11)
    jobs = jobs_for(["grid"], [4], [1.5], 2, 0)
    run_bench(jobs, settings, tmp_path, progress=False, executor=_fake_executor)
    assert json.loads((tmp_path / "run.json").read_text())["seeds"] == [0, 1]
    # run.json deleted, then a resume at other iterations
    (tmp_path / "run.json").unlink()
    with pytest.raises(RunDirectoryError, match=r"holds 2 record\(s\) but .*run.json is missing"):
        run_bench(jobs, other, tmp_path, progress=False, executor=_fake_executor)
    assert not (tmp_path / "run.json").exists()  # not rewritten with the new settings
    with pytest.raises(RunDirectoryError, match="is missing"):  # nor with the old ones
        run_bench(jobs, settings, tmp_path, progress=False, executor=_fake_executor)
    # a run.json of these settings, with a record of other settings in the file
    fresh = tmp_path / "fresh"
    run_bench(jobs, settings, fresh, progress=False, executor=_fake_executor)
    append_record(fresh / "episodes.jsonl", _fake_record(other, "mppi", 0))
    with pytest.raises(RunDirectoryError, match=f"record 3 .*settings id {other.fingerprint()}"):
        run_bench(jobs, settings, fresh, progress=False, executor=_fake_executor)


def test_a_directory_keeps_the_device_count_it_was_started_with(tmp_path):
    """run.json records the JAX device count of the run that started the directory; a resume
    with another count is refused in one line (float32 plans depend on the batch's split), an
    older run.json without a count is accepted and not given one, and Ray (count unknown) passes."""
    import jax

    from diffproj.bench.runner import check_run_file

    settings, jobs = BenchSettings(TINY), jobs_for(["grid"], [4], [1.5], 2, 0)
    run_bench(jobs, settings, tmp_path / "a", progress=False, executor=_fake_executor)
    stored = json.loads((tmp_path / "a" / "run.json").read_text())
    assert stored["host_devices"] == jax.device_count() and stored["seeds"] == [0, 1]
    records = read_records(tmp_path / "a" / "episodes.jsonl")
    other = jax.device_count() + 1
    with pytest.raises(RunDirectoryError, match=rf"driven on {jax.device_count()} JAX device\(s\), this run has {other}"):
        check_run_file(tmp_path / "a", settings, [2], records, host_devices=other)
    assert json.loads((tmp_path / "a" / "run.json").read_text()) == stored  # left as it was
    assert check_run_file(tmp_path / "a", settings, [2], records, host_devices=None) == (0, 2)  # Ray
    assert json.loads((tmp_path / "a" / "run.json").read_text())["host_devices"] == jax.device_count()
    old = tmp_path / "old"
    old.mkdir()
    (old / "run.json").write_text(json.dumps({k: v for k, v in stored.items() if k != "host_devices"}))
    assert check_run_file(old, settings, [3], records, host_devices=other) == (0, 3)
    assert "host_devices" not in json.loads((old / "run.json").read_text())


def test_weights_are_part_of_the_settings_and_a_directory_never_mixes_networks(tmp_path, capsys):
    """--weights: the file's checksum enters the settings id; records of a learned planner made
    with another network (the shipped weights replaced since) are refused, not resumed; bad
    --weights are one line, exit 2."""
    import shutil

    from diffproj.learn.weights import load_planner_model, shipped_weights

    shipped = shipped_weights("self-supervised")
    copy = tmp_path / "copy" / "mlp.eqx"
    copy.parent.mkdir()
    for suffix in (".eqx", ".json"):
        shutil.copy(shipped.with_suffix(suffix), copy.with_suffix(suffix))
    plain, given = BenchSettings(TINY), BenchSettings(TINY, weights=str(copy))
    assert given.fingerprint() != plain.fingerprint()
    assert given.to_dict()["weights"]["sha256"] == load_planner_model("self-supervised").meta["sha256"]
    assert "weights" not in plain.to_dict()  # the stored runs' settings ids do not change
    sha = load_planner_model("self-supervised").meta["sha256"][:12]

    def executor(job, settings):
        return _fake_record(settings, job.planner, job.seed) | {"planner_settings": {"weights_sha256": sha}}

    jobs = jobs_for(["self-supervised"], [4], [1.5], 2, 0)
    run_bench(jobs, plain, tmp_path / "run", progress=False, executor=executor)
    run_bench(jobs_for(["self-supervised"], [4], [1.5], 3, 0), plain, tmp_path / "run", progress=False,
              executor=executor)  # the same network: resumed
    path = tmp_path / "run" / "episodes.jsonl"
    lines = path.read_text().splitlines()
    lines[0] = lines[0].replace(sha, "0123456789ab")
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RunDirectoryError, match="self-supervised episodes made with weights .*0123456789ab"):
        run_bench(jobs_for(["self-supervised"], [4], [1.5], 4, 0), plain, tmp_path / "run", progress=False,
                  executor=executor)
    capsys.readouterr()
    for argv, words in ((["--planner", "grid", "--weights", str(copy)], ("--weights", "learned", "grid")),
                        (["--planner", "supervised", "--weights", str(copy)], ("'mlp'", "'cvae'")),
                        (["--planner", "supervised", "--weights", str(tmp_path / "none.eqx")],
                         ("--weights", "none.eqx", "cannot be read"))):
        rc, _, err = _main(["bench", *argv, "--out", str(tmp_path / "b"), "--quiet"], capsys)
        assert rc == 2
        _one_error_line(err, *words)
    with pytest.raises(ValueError, match="cannot be read"):
        BenchSettings(TINY, weights=str(tmp_path / "none.eqx"))


def test_a_record_outside_the_seed_range_is_refused_not_summarised(tmp_path, capsys):
    settings = BenchSettings(TINY)
    jobs = jobs_for(["grid"], [4], [1.5], 2, 0)
    run_bench(jobs, settings, tmp_path, progress=False, executor=_fake_executor)
    append_record(tmp_path / "episodes.jsonl", _fake_record(settings, "grid", 57))
    with pytest.raises(RunDirectoryError, match="record 3 .*seed 57, outside the seeds 0-1"):
        run_bench(jobs, settings, tmp_path, progress=False, executor=_fake_executor)
    assert json.loads((tmp_path / "summary.json").read_text())[0]["episodes"] == 2
    # more episodes, or another --seed, widen the range: nothing is refused
    run_bench(jobs_for(["grid"], [4], [1.5], 2, 100), settings, tmp_path / "b", progress=False,
              executor=_fake_executor)
    records = run_bench(jobs_for(["grid"], [4], [1.5], 3, 0), settings, tmp_path / "b", progress=False,
                        executor=_fake_executor)
    assert [r["seed"] for r in records] == [0, 1, 2]
    assert json.loads((tmp_path / "b" / "run.json").read_text())["seeds"] == [0, 101]


def test_summaries_are_rebuilt_on_every_run(tmp_path):
    settings = BenchSettings(TINY)
    jobs = jobs_for(["grid", "mppi"], [4], [1.5], 2, 0)
    run_bench(jobs, settings, tmp_path, progress=False, executor=_fake_executor)
    (tmp_path / "summary.json").write_text("{corrupt")
    (tmp_path / "summary.csv").write_text("")
    calls = []
    run_bench(jobs, settings, tmp_path, progress=False, executor=lambda j, s: calls.append(j))
    assert calls == []  # finished: nothing ran, and the summaries were rebuilt anyway
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert {(r["planner"], r["episodes"]) for r in rows} == {("grid", 2), ("mppi", 2)}
    assert (tmp_path / "summary.csv").read_text().startswith("planner,")


def test_finished_bench_rerun_replaces_a_corrupt_summary_and_names_a_corrupt_run_json(tmp_path, capsys):
    out = tmp_path / "run"
    rc, _, err = _main(BENCH + ["--episodes", "1", "--out", str(out)], capsys)
    assert rc == 0, err
    (out / "summary.json").write_text("\x00garbage")
    rc, _, err = _main(BENCH + ["--episodes", "1", "--out", str(out)], capsys)
    assert rc == 0 and json.loads((out / "summary.json").read_text())[0]["episodes"] == 1
    (out / "run.json").write_text('{"settings_id": ')
    rc, _, err = _main(BENCH + ["--episodes", "1", "--out", str(out)], capsys)
    assert rc == 2
    _one_error_line(err, str(out / "run.json"), "not valid JSON")
    # run.json deleted, then a resume at other iterations: refused, nothing rewritten
    (out / "run.json").unlink()
    other = list(BENCH)
    other[other.index("--iterations") + 1] = "3"
    rc, _, err = _main(other + ["--episodes", "1", "--out", str(out)], capsys)
    assert rc == 2 and not (out / "run.json").exists()
    _one_error_line(err, str(out / "episodes.jsonl"), "run.json is missing")


@pytest.mark.parametrize("kind", ["file", "under-a-file"])
def test_bench_out_that_is_not_a_directory_is_one_line_exit_2(tmp_path, capsys, kind):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    target = blocker if kind == "file" else blocker / "sub"
    rc, _, err = _main(BENCH + ["--episodes", "1", "--out", str(target)], capsys)
    assert rc == 2
    _one_error_line(err, "--out", str(target))
    assert blocker.read_text() == "x"


# ------------------------------------------------------------------ collect and train integrity
@pytest.fixture(scope="module")
def two_shards(tmp_path_factory):
    from diffproj.learn.collect import collect
    from diffproj.planners.cem import CEMConfig

    out = tmp_path_factory.mktemp("expert")
    collect(out, BenchSettings(TINY), lanes=[4], densities=[1.5], episodes=2, seed=0,
            cem=CEMConfig(rounds=2, elites=4), progress=False)
    return out


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("damage", ["truncate", "foreign", "missing"])
def test_collect_resume_names_a_damaged_shard_and_collects_it_again(two_shards, tmp_path, capsys, damage):
    from diffproj.learn.collect import collect
    from diffproj.learn.data import DatasetError, load_dataset, read_manifest
    from diffproj.planners.cem import CEMConfig

    data = _copy(two_shards, tmp_path / "data")
    before = {s["file"]: s["sha256"] for s in read_manifest(data)["shards"]}
    first, second = sorted(before)
    if damage == "truncate":  # as by truncate -s 100
        os.truncate(data / first, 100)
    elif damage == "foreign":
        (data / first).write_bytes((data / second).read_bytes())
    else:
        (data / first).unlink()
    with pytest.raises(DatasetError, match=first if damage != "missing" else "missing"):
        load_dataset(data)  # train refuses it too
    capsys.readouterr()
    entries = collect(data, BenchSettings(TINY), lanes=[4], densities=[1.5], episodes=2, seed=0,
                      cem=CEMConfig(rounds=2, elites=4), progress=False)
    err = capsys.readouterr().err
    assert f"shard {data / first}" in err and "collecting it again" in err, err
    assert "1 of 2 episodes already" in err
    assert [e["file"] for e in entries] == [first]
    assert {s["file"]: s["sha256"] for s in read_manifest(data)["shards"]} == before  # the same bytes again
    load_dataset(data)


def test_collect_cli_names_a_shard_not_in_the_manifest_and_refuses_another_recipe(two_shards, tmp_path, capsys):
    from diffproj.learn.collect import collect
    from diffproj.learn.data import DatasetError
    from diffproj.planners.cem import CEMConfig

    data = _copy(two_shards, tmp_path / "data")
    (data / "lanes4-d1.50-seed2.npz").write_bytes(b"from somewhere else")
    with pytest.raises(DatasetError, match="another recipe"):  # refused before any episode runs
        collect(data, BenchSettings(TINY), lanes=[4], densities=[1.5], episodes=3, seed=0,
                cem=CEMConfig(rounds=3, elites=4), progress=False)
    capsys.readouterr()
    collect(data, BenchSettings(TINY), lanes=[4], densities=[1.5], episodes=3, seed=0,
            cem=CEMConfig(rounds=2, elites=4), progress=False)
    err = capsys.readouterr().err
    assert "lanes4-d1.50-seed2.npz is not listed" in err and "2 of 3 episodes already" in err


def test_train_refuses_a_damaged_checkpoint_naming_it(two_shards, tmp_path):
    from diffproj.learn.models import ModelConfig
    from diffproj.learn.train import TrainConfig, train
    from diffproj.sim.settings import planner_config

    # without the projection (the ablation's loss): the check is the same, the compile is short
    cfg = TrainConfig(kind="mlp", projection=False, model=ModelConfig(hidden=8, depth=1), batch_size=2,
                      checkpoint_every=1, validation_fraction=0.5, steps=4)
    pconf = planner_config(BenchSettings(TINY), 4, 1.5)
    out = tmp_path / "run"
    train(two_shards, out, cfg, pconf, progress=False, steps=1)
    meta = json.loads((out / "checkpoint.json").read_text())
    assert len(meta["state_sha256"]) == 64 and len(meta["best_sha256"]) == 64
    state = (out / "checkpoint.eqx").read_bytes()
    (out / "checkpoint.eqx").write_bytes(state[:-7])
    with pytest.raises(ValueError, match=r"checkpoint.eqx does not match the checksum in .*checkpoint.json"):
        train(two_shards, out, cfg, pconf, progress=False, steps=2)
    (out / "checkpoint.eqx").write_bytes(state)
    (out / "checkpoint.json").write_text("{")
    with pytest.raises(ValueError, match="checkpoint.json is not a valid checkpoint file"):
        train(two_shards, out, cfg, pconf, progress=False, steps=2)


# ------------------------------------------------------------------ bounds
@pytest.mark.parametrize("value", ["99999999999", "2147483648"])
@pytest.mark.parametrize("command", [["plan"], BENCH[:3], ["collect"], ["render", "--planner", "idm"]])
def test_iterations_beyond_int32_are_one_line_exit_2(capsys, command, value):
    _argparse_refuses(cli.main, command + ["--iterations", value], capsys, "--iterations", "715827882", value)


@pytest.mark.parametrize("flag, value", [("--unroll", "2147483648"), ("--batch-size", "300000"),
                                         ("--steps", "99999999999"), ("--detached", "2147483648"),
                                         ("--detached", "-1")])
def test_train_sizes_are_bounded(capsys, flag, value):
    _argparse_refuses(cli.main, ["train", "cvae", "--data", "d", "--out", "o", flag, value], capsys, flag, value)


def test_compare_bounds_are_the_same(capsys):
    _argparse_refuses(compare.main, ["--iterations", "2147483648"], capsys, "--iterations", "715827882")
    _argparse_refuses(compare.main, ["--samples", "300000"], capsys, "--samples", str(argtypes.MAX_BATCH))


@pytest.mark.parametrize("command", [["plan"], BENCH[:3], ["collect"], ["render", "--planner", "idm"]])
def test_batch_beyond_the_memory_cap_is_one_line_exit_2(capsys, command):
    _argparse_refuses(cli.main, command + ["--batch", "300000"], capsys, "--batch", str(argtypes.MAX_BATCH))


def test_batch_within_the_flag_bound_but_over_the_cap_for_its_dtype(tmp_path, capsys):
    """--batch 51622 fits float32 but not float64: refused after parsing, before any work."""
    argv = ["--batch", str(argtypes.MAX_BATCH), "--dtype", "float64"]
    for command in (BENCH + ["--out", str(tmp_path / "b")], ["collect", "--out", str(tmp_path / "c"), "--quiet"],
                    ["render", "--planner", "idm", "--out", str(tmp_path / "e.gif")]):
        rc, _, err = _main(command + argv, capsys)
        assert rc == 2, command
        _one_error_line(err, f"--batch {argtypes.MAX_BATCH}", "4 GiB cap", "float64")
        assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()
    rc = compare.main(["--samples", "30000", "--quiet"])
    _one_error_line(capsys.readouterr().err, "--samples 30000", "cap", "1000 iterations")
    assert rc == 2


def test_episodes_and_seeds_are_bounded(tmp_path, capsys):
    for command in (BENCH, ["collect"]):
        _argparse_refuses(cli.main, command + ["--episodes", "10001"], capsys, "--episodes", "10000")
    rc, _, err = _main(["collect", "--seed", str(2**32 - 1), "--episodes", "2", "--out", str(tmp_path / "c")], capsys)
    assert rc == 2 and not (tmp_path / "c").exists()
    _one_error_line(err, "4294967296", "2^32 - 1")


def test_the_bounds_follow_from_their_derivation():
    assert argtypes.MAX_BATCH == argtypes.max_inputs("float32") == 51_622
    assert argtypes.max_inputs("float64") == argtypes.MAX_BATCH // 2
    assert 3 * argtypes.MAX_ITERATIONS <= 2**31 - 1 < 3 * (argtypes.MAX_ITERATIONS + 1)
    assert argtypes.memory_problem(argtypes.MAX_BATCH, "float32", what="x") is None
    assert argtypes.memory_problem(argtypes.MAX_BATCH + 1, "float32", what="x") is not None
    # the plan cap at the default 100 iterations, with history (README: about 50,600 / 25,300)
    assert argtypes.max_inputs("float32", iterations=100, history=True) == 50_638
    assert argtypes.max_inputs("float64", iterations=100, history=True) == 25_319


def test_max_retries_must_be_at_least_0(capsys):
    for command in (BENCH, ["collect"]):
        _argparse_refuses(cli.main, command + ["--max-retries", "-1"], capsys, "--max-retries", "-1")


# ------------------------------------------------------------------ plan: results files, batch
def _scene_file(tmp_path, scenes=(GOOD,), name="scenes.json"):
    path = tmp_path / name
    path.write_text(json.dumps({"scenes": list(scenes)}))
    return str(path)


def test_plan_json_replaces_out_and_keeps_it_when_the_run_fails(tmp_path, capsys, monkeypatch):
    out = tmp_path / "plan.jsonl"
    scenes = _scene_file(tmp_path, [dict(GOOD, name=f"s{i}") for i in range(2)])
    argv = ["plan", "--quiet", "--iterations", "3", "--scenes", scenes, "--json", str(out)]
    out.write_text('{"scene": "from an earlier run"}\n')
    assert _main(argv, capsys)[0] == 0  # a run replaces OUT (the README: it overwrites)
    old, old_summary = out.read_text(), summary_path(out).read_text()
    assert [json.loads(ln)["scene"] for ln in old.splitlines()] == ["s0", "s1"]
    import diffproj.io as dio

    calls = []

    def full_disk(fd):  # the second record's fsync finds the disk full
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(dio.os, "fsync", full_disk)
    rc, _, err = _main(argv, capsys)
    assert rc == 3
    line = _one_error_line(err, str(out), "No space left on device", "previous", "kept", "(exit 3)")
    assert ".partial" in line
    assert out.read_text() == old and summary_path(out).read_text() == old_summary


def test_plan_json_to_a_full_device_is_one_line_exit_3(tmp_path, capsys):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    rc, _, err = _main(["plan", "--quiet", "--iterations", "3", "--scenes", _scene_file(tmp_path),
                        "--json", "/dev/full"], capsys)
    assert rc == 3
    _one_error_line(err, "/dev/full", "No space left on device")
    assert not Path("/dev/full.summary.json").exists()


def test_plan_batch_plans_exactly_that_many_inputs(tmp_path, capsys):
    from diffproj.behaviour import default_grid
    from diffproj.scene_json import builtin_scenes

    scene = builtin_scenes()[0].scene
    assert default_grid(scene, 16).shape[0] == 15  # the grid rounds to 3 speeds x 5 offsets
    for batch in (1, 16, 17, 1000):
        grid = plan_command.plan_grid(scene, batch)
        assert grid.shape == (batch, 8) and len({tuple(r) for r in grid}) == batch
    assert (plan_command.plan_grid(scene, 1000) == default_grid(scene, 1000)).all()  # a full grid is kept as it is
    out = tmp_path / "p.jsonl"
    free = dict(GOOD)
    free.pop("behaviour")
    rc, _, err = _main(["plan", "--quiet", "--iterations", "2", "--batch", "16", "--scenes",
                        _scene_file(tmp_path, [free]), "--json", str(out)], capsys)
    assert rc == 0, err
    assert json.loads(out.read_text().splitlines()[0])["batch"] == 16


# ------------------------------------------------------------------ compare plug-ins
def exiting_solver(xi_star, scene, iterations, config):
    sys.exit(0)


def test_a_plugin_that_calls_sys_exit_is_a_named_plugin_bug(tmp_path, capsys):
    rc = compare.main(["--quiet", "--scenes", _scene_file(tmp_path), "--iterations", "3",
                       "--solver", f"{__name__}:exiting_solver"])
    err = capsys.readouterr().err
    assert rc == 3
    _one_error_line(err, f"{__name__}:exiting_solver", "sys.exit(0)", "plug-in")


@pytest.mark.parametrize("spec", [":f", "json:", ":", "a b:c", "json:dumps x"])
def test_malformed_solver_specs_are_one_line_exit_2(capsys, spec):
    rc = compare.main(["--quiet", "--solver", spec])
    assert rc == 2
    _one_error_line(capsys.readouterr().err, repr(spec))


# ------------------------------------------------------------------ scene files: file-level errors
@pytest.mark.parametrize("text, words", [
    ("[1, 2]", ("must contain a JSON object", "list at the top level")),
    ('{"scenes": 3}', ("field 'scenes' must be a list", "number")),
    ('{"scenes": {"a": 1}}', ("field 'scenes' must be a list", "object")),
    ("{}", ("missing the top-level field 'scenes'",)),
    ('{"scenes": [], "scenes": []}', ("key 'scenes' twice",)),
    ('{"scenes": [{"name": "a", "name": "b", "lanes": {"lower": -3, "upper": 3}, "ego": {"vx": 1, "vy": 0}}]}',
     ("key 'name' twice",)),
    ('{"scenes": [{"name": "a", "lanes": {"lower": -3, "upper": 3, "upper": 9}, "ego": {"vx": 1, "vy": 0}}]}',
     ("key 'upper' twice",)),
])
def test_file_level_scene_errors_name_the_file(tmp_path, capsys, text, words):
    path = tmp_path / "scenes.json"
    path.write_text(text)
    for main in (lambda a: cli.main(["plan", "--quiet", "--iterations", "2", *a]),
                 lambda a: compare.main(["--quiet", "--iterations", "2", *a])):
        rc = main(["--scenes", str(path)])
        assert rc == 2
        _one_error_line(capsys.readouterr().err, str(path), *words)


@pytest.mark.parametrize("model,flag,value", [("cvae", "--objective", "meta-cost"), ("cvae", "--meta-weight", "0.1"),
                                              ("cvae", "--lane-weight", "1"), ("mlp", "--residual-weight", "0")])
def test_a_loss_flag_of_the_other_network_is_one_line_exit_2(tmp_path, capsys, model, flag, value):
    rc, _, err = _main(["train", model, "--data", str(tmp_path / "none"), "--out", str(tmp_path / "run"), flag, value],
                       capsys)
    assert rc == 2
    _one_error_line(err, flag, "belong", model)
    assert not (tmp_path / "run").exists()
