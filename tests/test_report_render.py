"""Fig. 5 report from episode records, and the annotated episode films."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest
from PIL import Image

from diffproj.bench.report import load_records, make_report


def _record(planner, lanes, density, seed, collided, mean_speed, steps=5):
    return {"planner": planner, "lanes": lanes, "density": density, "seed": seed, "preset": "cpu",
            "collided": collided, "off_road": False, "mean_speed": mean_speed, "steps": steps,
            "sim_time_s": 0.2 * steps, "speed": [mean_speed] * steps,
            "timing": {"plan_ms": [1.0] * steps}}


RECORDS = [
    _record("grid", 2, 1.0, 0, False, 10.0),
    _record("grid", 2, 1.0, 1, False, 12.0),
    _record("grid", 2, 1.0, 2, True, 0.5, steps=2),  # crashed: out of the speed, not a 0
    _record("mppi", 2, 1.0, 0, False, 9.0),
    _record("mppi", 2, 1.0, 1, False, 9.0),
    _record("grid", 2, 2.5, 0, False, 8.0),
    _record("mppi", 2, 2.5, 0, True, 3.0),  # every mppi episode at 2.5 crashed
    _record("mppi", 2, 2.5, 1, True, 4.0),
]


def _write(path, records, tail=""):
    path.write_text("".join(json.dumps(r) + "\n" for r in records) + tail)


def test_load_records_skips_torn_last_line(tmp_path, capsys):
    path = tmp_path / "episodes.jsonl"
    _write(path, RECORDS, tail='{"planner": "grid", "lan')
    records = load_records(path)
    assert records == RECORDS
    assert "torn" in capsys.readouterr().err
    assert load_records(tmp_path) == RECORDS  # the directory works too


def test_load_records_rejects_torn_middle_line(tmp_path):
    path = tmp_path / "episodes.jsonl"
    path.write_text(json.dumps(RECORDS[0]) + "\n" + '{"planner": "gr\n' + json.dumps(RECORDS[1]) + "\n")
    with pytest.raises(ValueError, match="line 2"):
        load_records(path)
    with pytest.raises(FileNotFoundError):
        load_records(tmp_path / "nothing")


def test_make_report_numbers(tmp_path, capsys):
    _write(tmp_path / "episodes.jsonl", RECORDS, tail='{"planner": "mppi", "seed": 3, ')
    out = tmp_path / "report"
    paths = make_report(tmp_path, out)
    assert [p.name for p in paths] == ["fig5.png", "fig5.json", "speed_traces.png"]
    for p in paths:
        assert p.is_file() and p.parent == out
    for p in (paths[0], paths[2]):
        with Image.open(p) as im:
            assert im.format == "PNG" and im.width > 400
    fig = json.loads(paths[1].read_text())
    assert fig["episodes"] == len(RECORDS)
    assert fig["planners"] == ["grid", "mppi"]
    groups = {(g["planner"], g["lanes"], g["density"]): g for g in fig["groups"]}
    assert set(groups) == {("grid", 2, 1.0), ("mppi", 2, 1.0), ("grid", 2, 2.5), ("mppi", 2, 2.5)}
    g = groups["grid", 2, 1.0]
    assert (g["episodes"], g["collisions"], g["collision_free_episodes"]) == (3, 1, 2)
    assert g["collision_rate_pct"] == pytest.approx(100.0 / 3.0)
    assert g["mean_speed"] == pytest.approx(11.0)  # (10 + 12) / 2: the crash is left out
    assert g["speed_std"] == pytest.approx(1.0)
    assert g["seeds"] == [0, 1, 2]
    m = groups["mppi", 2, 1.0]
    assert (m["collision_rate_pct"], m["mean_speed"], m["speed_std"]) == (0.0, 9.0, 0.0)
    crashed = groups["mppi", 2, 2.5]
    assert crashed["collision_rate_pct"] == 100.0
    assert crashed["mean_speed"] is None and crashed["speed_std"] is None
    assert "crashed" in crashed["note"]
    assert groups["grid", 2, 2.5]["mean_speed"] == 8.0
    columns = {c["lanes"]: c for c in fig["columns"]}
    assert list(columns) == [2, 4]
    assert columns[2]["note"] is None and columns[2]["densities"] == [1.0, 2.5]
    assert columns[4]["note"] == "no records" and columns[4]["episodes"] == 0
    assert any("four-lane" in n for n in fig["notes"]) and any("all episodes crashed" in n for n in fig["notes"])
    err = capsys.readouterr().err
    assert "torn" in err and "no records" in err


def test_make_report_defaults_to_the_records_directory(tmp_path):
    _write(tmp_path / "episodes.jsonl", RECORDS[:2] + [_record("grid", 4, 1.0, 0, False, 7.0)])
    paths = make_report(tmp_path)
    assert all(p.parent == tmp_path for p in paths)
    fig = json.loads((tmp_path / "fig5.json").read_text())
    assert [c["note"] for c in fig["columns"]] == [None, None]
    with pytest.raises(ValueError, match="no episode records"):
        (tmp_path / "empty").mkdir()
        (tmp_path / "empty" / "episodes.jsonl").write_text("")
        make_report(tmp_path / "empty")


# --- rendering -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny():
    from diffproj.config import PlannerConfig
    from diffproj.planners import make_planner
    from diffproj.sim.config import get_preset, projection_for

    sim = get_preset("cpu").sim.replace(lanes=4, vehicles_density=2.5, duration=0.6)
    planner = make_planner("grid", PlannerConfig(projection=projection_for(sim, iterations=5)), 16)
    return planner, sim


def test_render_gif(tiny, tmp_path):
    from diffproj.bench.render import render_episode
    from diffproj.sim.episode import run_episode

    planner, sim = tiny
    out = tmp_path / "film" / "episode.gif"
    result = render_episode(planner, sim, 3, out, max_candidates=8)
    assert result["path"] == str(out) and out.is_file()
    assert result["frames"] == result["steps"] >= 2
    with Image.open(out) as im:
        assert im.size == (900, 300)
        assert im.n_frames == result["frames"]
        assert im.info["duration"] == 200  # one frame per 5 Hz planning step
        im.seek(0)
        first = np.asarray(im.convert("RGB"))
    # the drawing is on top of the highway-env frame: the chosen plan is magenta there
    magenta = (first[..., 0] > 200) & (first[..., 1] < 120) & (first[..., 2] > 200)
    assert magenta.sum() > 50
    # rendering changes nothing in the episode itself
    plain = run_episode(planner, sim, 3)
    strip = ("timing", "frames", "path")
    assert {k: v for k, v in result.items() if k not in strip} == {k: v for k, v in plain.items() if k not in strip}


def test_render_rejects_bad_outputs(tiny, tmp_path, monkeypatch):
    from diffproj.bench import render

    planner, sim = tiny
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        render.render_episode(planner, sim, 0, tmp_path / "episode.avi")
    monkeypatch.setattr(render, "find_ffmpeg", lambda: None)
    with pytest.raises(RuntimeError, match="install ffmpeg"):
        render.render_episode(planner, sim, 0, tmp_path / "episode.mp4")
    assert not list(tmp_path.iterdir())


def test_render_mp4_streams_frames_to_ffmpeg(tiny, tmp_path, monkeypatch):
    """The MP4 path with a stand-in ffmpeg that stores the raw frames it is piped."""
    from diffproj.bench import render

    fake = tmp_path / "ffmpeg"
    fake.write_text('#!/bin/sh\nfor last; do :; done\ncat > "$last"\n')
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setattr(render, "find_ffmpeg", lambda: str(fake))
    planner, sim = tiny
    out = tmp_path / "episode.mp4"
    result = render.render_episode(planner, sim, 0, out, fps=2)
    assert os.path.getsize(out) == result["frames"] * 900 * 300 * 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.mp4", "ffmpeg"]  # no temporary left
