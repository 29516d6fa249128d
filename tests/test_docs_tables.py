"""The tables in docs/driving.md and docs/results.md are those the stored records give.

``python docs/driving_tables.py --write`` prints every table between its BEGIN / END markers
from the records under docs/driving/; a table written while a run was still going, or left
behind when the records changed, differs from what the records give now.
"""

import importlib.util
from pathlib import Path

DOCS = Path(__file__).resolve().parent.parent / "docs"


def _tables_module():
    spec = importlib.util.spec_from_file_location("driving_tables", DOCS / "driving_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_stored_tables_match_the_records():
    tables = _tables_module()
    written = [f"{path.name}:{name}" for path in tables.DOCS for name in tables.SECTIONS
               if f"<!-- BEGIN {name} -->" in path.read_text()]
    assert len(written) >= 10  # the main, criteria, paired, learned, forensic, study and sweep tables
    assert tables.stale() == []


def test_the_shipped_networks_drove_the_tables_and_the_variant_runs_repeat_them():
    """Every learned episode in the tables was driven by the shipped network (its checksum in
    the record), and the variants' run of the shipped MLP (docs/learning/variants, w = 0.01)
    gave the same episodes as the tables' self-supervised cells at density 3.0, seed by seed."""
    import json

    tables = _tables_module()
    weights = DOCS.parent / "diffproj" / "data" / "weights"
    shipped = {name: json.loads((weights / f"{kind}-cpu.json").read_text())["sha256"][:12]
               for name, kind in (("supervised", "cvae"), ("self-supervised", "mlp"),
                                  ("supervised-noproj", "cvae-noproj"), ("self-supervised-noproj", "mlp-noproj"))}
    seen = set()
    for directory in ("cpu-4-lane", "cpu-2-lane", "cpu-4-lane-extra", "cpu-2-lane-extra", "cpu-4-lane-iter25",
                      "cpu-2-lane-iter25", "cpu-4-lane-iter75", "cpu-2-lane-iter75"):
        for r in tables.records(directory):
            if r["planner"] in shipped:
                assert r["planner_settings"]["weights_sha256"] == shipped[r["planner"]], (directory, r["seed"])
                seen.add((directory, r["planner"]))
    assert len(seen) >= 16
    for lanes in (4, 2):
        variant = tables.read_records(tables.VARIANTS / f"mlp-w0.01-{lanes}-lane" / "episodes.jsonl")
        table = {r["seed"]: r for r in tables.records(f"cpu-{lanes}-lane")
                 if r["planner"] == "self-supervised" and r["density"] == 3.0}
        assert len(variant) == 50 and set(table) == {r["seed"] for r in variant}
        for r in variant:
            assert r["planner_settings"]["weights_sha256"] == shipped["self-supervised"]
            other = table[r["seed"]]
            assert (r["collided"], r["off_road"], r["mean_speed"]) == (other["collided"], other["off_road"],
                                                                       other["mean_speed"]), r["seed"]


def test_the_weights_readme_states_the_shipped_checksums():
    import json
    import re

    weights = DOCS.parent / "diffproj" / "data" / "weights"
    text = (weights / "README.md").read_text()
    rows = re.findall(r"\| `([a-z-]+-cpu)\.eqx` \| `([0-9a-f]{16})` \| (\d+) \|", text)
    assert {name for name, _, _ in rows} == {"cvae-cpu", "mlp-cpu", "cvae-noproj-cpu", "mlp-noproj-cpu"}
    for name, sha, step in rows:
        meta = json.loads((weights / f"{name}.json").read_text())
        assert meta["sha256"].startswith(sha) and meta["selected"]["step"] == int(step), name


def test_the_retrained_networks_drove_their_rows():
    """Each row of the retrain table (docs/learning/retrain.sh) was driven by the network whose
    description it names (its checksum in every record), 50 episodes per road, paired with grid's
    50 on the same seeds."""
    import json

    tables = _tables_module()
    shipped = json.loads((DOCS.parent / "diffproj" / "data" / "weights" / "mlp-cpu.json").read_text())["sha256"]
    for _, prefix, weights in tables.RETRAIN_ROWS:
        sha = shipped if weights is None else json.loads((tables.RETRAIN / weights).read_text())["sha256"]
        for lanes in (4, 2):
            rs = tables.read_records(tables.RETRAIN / f"{prefix}-{lanes}-lane" / "episodes.jsonl")
            grid = tables.read_records(tables.RETRAIN / f"grid-{lanes}-lane" / "episodes.jsonl")
            assert len(rs) == 50 and {r["seed"] for r in rs} == {r["seed"] for r in grid} == set(range(50))
            assert all(r["planner_settings"]["weights_sha256"] == sha[:12] for r in rs), (prefix, lanes)


def test_the_speed_profile_table_is_the_stored_one():
    """docs/results.md's table of the samplers' proposed speeds is what docs/learning/
    speed_profiles.py prints from docs/figures/speed_profiles.json, and that JSON was made with
    the shipped networks (their checksums) on the 88 scenes of the convergence measurement."""
    import json

    spec = importlib.util.spec_from_file_location("speed_profiles", DOCS / "learning" / "speed_profiles.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    stored = json.loads((DOCS / "figures" / "speed_profiles.json").read_text())
    text = (DOCS / "results.md").read_text()
    written = text.split("<!-- BEGIN speed-profiles -->\n")[1].split("\n<!-- END speed-profiles -->")[0]
    assert written == module.table(stored["summary"])
    assert stored["scenes"] == len(stored["rows"]) == 88
    weights = DOCS.parent / "diffproj" / "data" / "weights"
    for name, kind in (("supervised", "cvae"), ("self-supervised", "mlp"), ("supervised-noproj", "cvae-noproj"),
                       ("self-supervised-noproj", "mlp-noproj")):
        assert stored["weights_sha256"][name] == json.loads((weights / f"{kind}-cpu.json").read_text())["sha256"][:16]


def test_the_grid_share_rows_were_driven_as_they_say():
    """Each row of the grid-share table (docs/learning/grid_share.sh) holds 50 episodes per road on
    the seeds of the grid run it is paired with, driven by the shipped network; the mixed rows with
    their share of the batch from the grid (``GRID_SHARES``: a tenth, 24 of 250 rows, road_grid
    keeping 3 speeds x 8 offsets; half, 119 rows), in their settings and in every record, and the
    rows alone without; every record (the grid's too) holds the kind of each step's sample; the
    mixed convergence summaries were measured with the same shares."""
    import json

    tables = _tables_module()
    weights = DOCS.parent / "diffproj" / "data" / "weights"
    shipped = {name: json.loads((weights / f"{kind}-cpu.json").read_text())["sha256"][:12]
               for name, kind in (("supervised", "cvae"), ("self-supervised", "mlp"))}
    for _, prefix, _, sampler, _ in tables.GRID_SHARE_ROWS:
        mixed = prefix in tables.GRID_SHARES
        share, rows = tables.GRID_SHARES.get(prefix, (None, None))
        for lanes in (4, 2):
            rs = tables._grid_share_run(prefix, lanes)
            grid = tables.read_records(tables.RETRAIN / f"grid-{lanes}-lane" / "episodes.jsonl")
            assert len(rs) == 50 and {r["seed"] for r in rs} == {r["seed"] for r in grid} == set(range(50)), prefix
            for r in rs:
                settings = r["planner_settings"]
                assert r["planner"] == sampler and settings["weights_sha256"] == shipped[sampler], (prefix, r["seed"])
                assert (settings.get("grid_share"), settings.get("grid_rows")) == (share, rows)
                # the grid-share-kinds table counts these; grid rows only where the batch has them
                assert len(r["sample_kind"]) == r["steps"] and ("grid" in r["sample_kind"]) <= mixed, (prefix, r["seed"])
            assert all(len(r["sample_kind"]) == r["steps"] for r in grid)
            if mixed:
                run = json.loads((tables.GRID_SHARE / f"{prefix}-{lanes}-lane" / "run.json").read_text())
                assert run["grid_share"] == share
    for name, share in (("convergence.json", 0.1), ("convergence-half.json", 0.5)):
        convergence = json.loads((tables.GRID_SHARE / name).read_text())
        assert convergence["settings"]["grid_share"] == share and len(convergence["scenes"]) == 88


def test_the_spread_rows_were_driven_as_they_say():
    """The spread table (docs/learning/spread.sh): each shipped network with the shifts of
    ``SPREAD_SHIFT`` in run.json and in every record, 50 episodes per road and density (the CVAE at
    3.0 only) on the seeds 0-49 of the grid runs it is paired with (grid at 3.0 from
    docs/learning/retrain) and of its runs without shifts; its convergence summary measured with
    the same shifts and network."""
    import json

    tables = _tables_module()
    weights = DOCS.parent / "diffproj" / "data" / "weights"
    shift = {"speed_mps": tables.SPREAD_SHIFT[0], "offset_m": tables.SPREAD_SHIFT[1]}
    for planner, prefix, without in tables.SPREAD_ROWS:
        kind = "mlp" if planner == "self-supervised" else "cvae"
        shipped = json.loads((weights / f"{kind}-cpu.json").read_text())["sha256"]
        for lanes in (4, 2):
            run = tables.SPREAD / f"{prefix}-{lanes}-lane"
            assert json.loads((run / "run.json").read_text())["shift_std"] == list(tables.SPREAD_SHIFT)
            rs = tables.read_records(run / "episodes.jsonl")
            grid = tables._spread_grid(lanes)
            alone = tables.read_records(Path(f"{without}-{lanes}-lane") / "episodes.jsonl")
            densities = (1.5, 2.5, 3.0) if planner == "self-supervised" else (3.0,)
            assert {r["density"] for r in rs} == set(densities)
            for density in densities:
                mine = [r for r in rs if r["density"] == density]
                theirs = [r for r in grid if r["density"] == density]
                assert {r["seed"] for r in mine} == {r["seed"] for r in theirs} == set(range(50)), (lanes, density)
                assert len(mine) == len(theirs) == 50
            assert {r["seed"] for r in alone if r["density"] == 3.0} == set(range(50))
            assert all(r["planner"] == planner and r["planner_settings"]["shift_std"] == shift for r in rs)
            assert all(r["planner_settings"]["weights_sha256"] == shipped[:12] for r in rs + alone)
            assert all("shift_std" not in r["planner_settings"] for r in grid + alone)
        name = "convergence-shift.json" if planner == "self-supervised" else "convergence-shift-cvae.json"
        convergence = json.loads((tables.SPREAD / name).read_text())
        assert convergence["settings"]["shift_std"] == list(tables.SPREAD_SHIFT)
        assert convergence["settings"]["weights"][planner]["sha256"] == shipped[:16]
