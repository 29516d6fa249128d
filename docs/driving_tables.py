"""Print the markdown tables of docs/driving.md and docs/results.md from the stored records.

    python docs/driving_tables.py [--section NAME]     # print
    python docs/driving_tables.py --write              # into docs/driving.md and docs/results.md

Reads the episodes written by docs/driving/full_table.sh (docs/driving/cpu-{4,2}-lane,
cpu-{4,2}-lane-published, -extra, -iter25 and -iter75), docs/learning/variants.sh
(docs/learning/variants), docs/learning/retrain.sh (docs/learning/retrain), docs/learning/grid_share.sh
(docs/learning/grid-share),
docs/driving/step_study.sh (docs/driving/step-study; with ``penalty``,
docs/driving/penalty-study) and the preset sweep (docs/driving/preset-sweep). Cells still running are printed with the episodes they have.
Rates are counts with 95 % Wilson intervals, speeds collision-free means with 95 % t intervals
(``diffproj.bench.summary``); paired comparisons use the same seeds and the exact McNemar test
of ``diffproj report A B``; the collision categories are those of ``diffproj report --collisions``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import io
from pathlib import Path

from diffproj.bench.forensic_report import collision_report  # noqa: F401  (the same categories)
from diffproj.bench.records import read_records
from diffproj.bench.report import paired_rows
from diffproj.bench.summary import summarise
from diffproj.sim.forensic import CATEGORIES, collision_rows

ROOT = Path(__file__).resolve().parent / "driving"
LEARNED = ["supervised", "self-supervised", "supervised-noproj", "self-supervised-noproj"]
ORDER = ["grid", "batch", "mppi", *LEARNED, "idm"]
SHORT = {"drove_known_collision_with_feasible_alternative": "drove a known collision", "hit_car_seen_late": "seen late",
         "prediction_wrong": "prediction wrong", "no_feasible_sample": "no feasible sample",
         "infeasible_start": "infeasible start", "tracking_error": "tracking error",
         "feasible_plans_only": "feasible plans only"}
CAUSE = {"rear_ended_by_traffic": "rear-ended", "ego_into_car_ahead": "into car ahead",
         "side_ego_lane_change": "side, ego's lane change", "side_other_lane_change": "side, other's lane change",
         "into_crashed_or_stopped": "into stopped car", "unknown": "?"}
#: collisions per 50 episodes that the safe step must not exceed, for grid and batch
MAX_COLLISIONS = 2


def records(name: str) -> list[dict]:
    path = ROOT / name / "episodes.jsonl"
    return read_records(path) if path.exists() else []


def _rate(k: int, n: int, low, high) -> str:
    return f"{k}/{n} [{100 * low:.0f}, {100 * high:.0f}] %" if n else "-"


def _speed(r: dict) -> str:
    if r["mean_speed"] is None:
        return "-"
    if r["speed_ci_low"] is None:
        return f"{r['mean_speed']:.2f} ({r['speed_episodes']})"
    return f"{r['mean_speed']:.2f} [{r['speed_ci_low']:.2f}, {r['speed_ci_high']:.2f}] ({r['speed_episodes']})"


def _steps(r: dict) -> str:
    n = r["planned_steps"]
    if not n:
        return "-"
    feasible = r["driven_infeasible_with_feasible_sample"]
    return (f"{100 * r['driven_infeasible_steps'] / n:.1f} / {100 * r['driven_infeasible_outside_starts'] / n:.1f} / "
            f"{'-' if feasible is None else f'{100 * feasible / n:.2f}'}")


def _speed_diff(p: dict) -> str:
    """Mean paired speed difference of a ``paired_rows`` row, its interval and pair count."""
    if p["speed_diff_mean"] is None:
        return "-"
    ci = "" if p["speed_diff_ci"][0] is None else f" [{p['speed_diff_ci'][0]:+.2f}, {p['speed_diff_ci'][1]:+.2f}]"
    return f"{p['speed_diff_mean']:+.2f}{ci} ({p['speed_pairs']})"


def _outcome(rs: list[dict]) -> str:
    """"collisions/episodes, off-road episodes, speed [CI] (n)" of one cell's records, or "-"."""
    row = summarise(rs)
    return f"{row[0]['collisions']}/{row[0]['episodes']}, {row[0]['off_road_episodes']}, {_speed(row[0])}" if row else "-"


def _first_pair(mine: list[dict], other: list[dict]) -> dict | None:
    """The ``paired_rows`` row of one cell's records against another's, None when they share no seed."""
    pairs = [p for p in (paired_rows(mine, other) if mine and other else []) if p["paired_episodes"]]
    return pairs[0] if pairs else None


def _causes(r: dict) -> str:
    parts = [f"{label} {r[f'cause_{c}']}" for c, label in CAUSE.items() if r.get(f"cause_{c}")]
    return ", ".join(parts) or "-"


def _categories(rs: list[dict]) -> dict[tuple, collections.Counter]:
    out: dict[tuple, collections.Counter] = collections.defaultdict(collections.Counter)
    for r in rs:
        f = collision_rows(r)
        if f is not None:
            out[(r["planner"], float(r["density"]))][f["summary"]["category"]] += 1
    return out


def main_table(lanes: int) -> None:
    rs = records(f"cpu-{lanes}-lane")
    rows = summarise(rs)
    cats = _categories(rs)
    print("| planner | density | collisions [95 % CI] | off-road [95 % CI] | speed m/s [95 % CI] (n) | "
          "steps driving c_res > 0.01: all / outside infeasible starts / with a feasible sample (%) | "
          "collision causes | what preceded them | plan ms median |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in ORDER:
        for r in sorted((r for r in rows if r["planner"] == name), key=lambda r: r["density"]):
            cat = cats.get((name, r["density"]), {})
            what = ", ".join(f"{SHORT[c]} {cat[c]}" for c in CATEGORIES if cat.get(c)) or "-"
            ms = "-" if name == "idm" else f"{r['plan_ms_median']:.0f}"
            print(f"| {name} | {r['density']} | "
                  f"{_rate(r['collisions'], r['episodes'], r['collision_ci_low'], r['collision_ci_high'])} | "
                  f"{_rate(r['off_road_episodes'], r['episodes'], r['off_road_ci_low'], r['off_road_ci_high'])} | "
                  f"{_speed(r)} | {_steps(r) if name != 'idm' else '-'} | {_causes(r)} | {what} | {ms} |")


def criteria(lanes: int) -> None:
    rows = summarise(records(f"cpu-{lanes}-lane"))
    idm = {r["density"]: r for r in rows if r["planner"] == "idm"}
    print("| planner | density | collisions (<= 2 of 50) | speed / idm speed (>= 1) | steps with c_res > 0.01 "
          "outside infeasible starts while a feasible sample existed (<= 1 %) |")
    print("|---|---|---|---|---|")
    for name in ("grid", "batch"):
        for r in sorted((r for r in rows if r["planner"] == name), key=lambda r: r["density"]):
            ref = idm.get(r["density"])
            ratio = "-" if ref is None or r["mean_speed"] is None else f"{r['mean_speed'] / ref['mean_speed']:.2f}"
            ok_c = "met" if r["collisions"] <= MAX_COLLISIONS and r["episodes"] >= 50 else "not met"
            ok_s = "-" if ratio == "-" else ("met" if float(ratio) >= 1.0 else "not met")
            n = r["planned_steps"]
            share = r["driven_infeasible_with_feasible_sample"]
            ok_f = "-" if share is None or not n else f"{100 * share / n:.2f} % " + ("met" if share <= 0.01 * n else "not met")
            print(f"| {name} | {r['density']} | {r['collisions']}/{r['episodes']} {ok_c} | {ratio} {ok_s} | {ok_f} |")


def paired(lanes: int) -> None:
    safe, published = records(f"cpu-{lanes}-lane"), records(f"cpu-{lanes}-lane-published")
    print("| planner | density | pairs | collided: safe / published | only safe | only published | McNemar p | "
          "speed safe - published m/s [95 % CI] (n) |")
    print("|---|---|---|---|---|---|---|---|")
    mine = [r for r in safe if r["planner"] in ("grid", "batch")]
    for p in (paired_rows(mine, published) if mine and published else []):
        if not p["paired_episodes"]:
            continue
        speed = _speed_diff(p)
        print(f"| {p['a']} | {p['density']} | {p['paired_episodes']} | {p['collided_a']} / {p['collided_b']} | "
              f"{p['only_a']} | {p['only_b']} | {p['mcnemar_exact_p']:.3g} | {speed} |")
    rows = summarise(published)
    print()
    print("| planner (published step) | density | collisions [95 % CI] | speed m/s [95 % CI] (n) | steps driving "
          "c_res > 0.01 (%): all / outside infeasible starts / with a feasible sample |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['planner']} | {r['density']} | "
              f"{_rate(r['collisions'], r['episodes'], r['collision_ci_low'], r['collision_ci_high'])} | "
              f"{_speed(r)} | {_steps(r)} |")


def learned_vs_grid(lanes: int) -> None:
    rs = records(f"cpu-{lanes}-lane")
    grid = [r for r in rs if r["planner"] == "grid"]
    print("| planner | density | pairs | collided: planner / grid | only planner | only grid | McNemar p | "
          "speed planner - grid m/s [95 % CI] (n) |")
    print("|---|---|---|---|---|---|---|---|")
    for name in (*LEARNED, "batch", "mppi"):
        mine = [r for r in rs if r["planner"] == name]
        for p in (paired_rows(mine, grid) if mine and grid else []):
            if not p["paired_episodes"]:
                continue
            speed = "-" if p["speed_diff_mean"] is None or p["speed_diff_ci"][0] is None else (
                f"{p['speed_diff_mean']:+.2f} [{p['speed_diff_ci'][0]:+.2f}, {p['speed_diff_ci'][1]:+.2f}] "
                f"({p['speed_pairs']})")
            print(f"| {name} | {p['density']} | {p['paired_episodes']} | {p['collided_a']} / {p['collided_b']} | "
                  f"{p['only_a']} | {p['only_b']} | {p['mcnemar_exact_p']:.3g} | {speed} |")


def ablation() -> None:
    """Each learned planner against its ``-noproj`` ablation (the same network trained without
    the projection layer), paired on the tables' seeds: collisions, off-road episodes (exact
    McNemar on the discordant pairs) and the speed difference on the episodes both finish."""
    from scipy.stats import binomtest

    from diffproj.bench.summary import mean_interval

    print("| road | network | density | collided: trained through the projection / ablation | off-road: projection / "
          "ablation, only projection / only ablation (McNemar p) | speed projection - ablation m/s [95 % CI] (n) |")
    print("|---|---|---|---|---|---|")
    for lanes in (4, 2):
        index = {(r["planner"], float(r["density"]), r["seed"]): r for r in records(f"cpu-{lanes}-lane")}
        for name in ("supervised", "self-supervised"):
            pooled = [0, 0]
            for density in (1.5, 2.5, 3.0):
                keys = [k for k in index if k[:2] == (name, density) and (f"{name}-noproj", density, k[2]) in index]
                if not keys:
                    continue
                pairs = [(index[k], index[(f"{name}-noproj", density, k[2])]) for k in keys]
                only_a = sum(a["off_road"] and not b["off_road"] for a, b in pairs)
                only_b = sum(b["off_road"] and not a["off_road"] for a, b in pairs)
                pooled[0] += only_a
                pooled[1] += only_b
                p = float(binomtest(only_a, only_a + only_b, 0.5).pvalue) if only_a + only_b else 1.0
                diffs = [a["mean_speed"] - b["mean_speed"] for a, b in pairs if not a["collided"] and not b["collided"]]
                mean, low, high = mean_interval(diffs)
                speed = _speed_diff({"speed_diff_mean": mean, "speed_diff_ci": [low, high], "speed_pairs": len(diffs)})
                print(f"| {lanes} lanes | {name} | {density} | {sum(a['collided'] for a, _ in pairs)} / "
                      f"{sum(b['collided'] for _, b in pairs)} of {len(pairs)} | "
                      f"{sum(a['off_road'] for a, _ in pairs)} / {sum(b['off_road'] for _, b in pairs)}, "
                      f"{only_a} / {only_b} ({p:.2g}) | {speed} |")
            if sum(pooled):
                p = float(binomtest(pooled[0], sum(pooled), 0.5).pvalue)
                print(f"| {lanes} lanes | {name} | the three pooled | - | only projection / only ablation "
                      f"{pooled[0]} / {pooled[1]} ({p:.2g}) | - |")


def learned_100(lanes: int) -> None:
    """Density 3.0 with 100 episodes per planner: the tables' seeds 0-49 (cpu-L-lane) and seeds
    50-99 (cpu-L-lane-extra); each planner alone, then paired with grid on the same seeds."""
    rs = [r for r in records(f"cpu-{lanes}-lane") + records(f"cpu-{lanes}-lane-extra")
          if r["density"] == 3.0 and r["planner"] in ("grid", *LEARNED)]
    grid = [r for r in rs if r["planner"] == "grid"]
    print("| planner | episodes | collisions [95 % CI] | off-road [95 % CI] | speed m/s [95 % CI] (n) | "
          "collided: planner / grid, only planner / only grid (McNemar p) | speed planner - grid m/s [95 % CI] (n) |")
    print("|---|---|---|---|---|---|---|")
    for name in ("grid", *LEARNED):
        mine = [r for r in rs if r["planner"] == name]
        if not mine:
            continue
        (r,) = summarise(mine)
        pair, speed = "-", "-"
        if name != "grid" and grid:
            (p,) = paired_rows(mine, grid)
            pair = (f"{p['collided_a']} / {p['collided_b']}, {p['only_a']} / {p['only_b']} "
                    f"({p['mcnemar_exact_p']:.3g})")
            speed = _speed_diff(p)
        print(f"| {name} | {r['episodes']} | "
              f"{_rate(r['collisions'], r['episodes'], r['collision_ci_low'], r['collision_ci_high'])} | "
              f"{_rate(r['off_road_episodes'], r['episodes'], r['off_road_ci_low'], r['off_road_ci_high'])} | "
              f"{_speed(r)} | {pair} | {speed} |")


def iterations_table() -> None:
    """The paper's Table I: collisions of 50 and collision-free mean speed at density 3.0 with 25 /
    50 / 75 projection iterations per step (cpu-L-lane-iter25, the tables' cpu-L-lane, -iter75)."""
    print("| road | planner | 25 iterations: collisions, speed m/s [95 % CI] | 50 | 75 |")
    print("|---|---|---|---|---|")
    for lanes in (4, 2):
        sources = {25: records(f"cpu-{lanes}-lane-iter25"), 50: records(f"cpu-{lanes}-lane"),
                   75: records(f"cpu-{lanes}-lane-iter75")}
        for name in ("supervised", "self-supervised", "grid"):
            cells = []
            for k, rs in sources.items():
                mine = [r for r in rs if r["planner"] == name and r["density"] == 3.0]
                if not mine:
                    cells.append("-")
                    continue
                (r,) = summarise(mine)
                cells.append(f"{r['collisions']}/{r['episodes']}, {_speed(r)}")
            print(f"| {lanes} lanes | {name} | " + " | ".join(cells) + " |")


def _read(path: Path) -> list[dict]:
    return read_records(path) if path.exists() else []


def _convergence(path: Path, sampler: str) -> tuple[str, str]:
    """(share of ``sampler``'s samples with c_res <= 1e-2 after 50 iterations with restarts,
    scenes covered), each with grid's in brackets, from a docs/learned_convergence.py summary."""
    import json

    if not path.exists():
        return "-", "-"
    summary = json.loads(path.read_text())["summary"]
    mine, grid = summary[sampler]["restarts/50"], summary["grid"]["restarts/50"]
    return (f"{100 * mine['share']:.1f} % ({100 * grid['share']:.1f} %)",
            f"{mine['covered_scenes']} ({grid['covered_scenes']})")


VARIANTS = Path(__file__).resolve().parent / "learning" / "variants"
#: (row label, directory prefix under VARIANTS or None for the shipped network in the tables,
#: the planner that drove it, which is also the sampler of its convergence summary)
VARIANT_ROWS = [("MLP, meta-cost, w = 0.003", "mlp-w0.003", "self-supervised"),
                ("MLP, meta-cost, w = 0.01 (shipped)", "mlp-w0.01", "self-supervised"),
                ("MLP, meta-cost, w = 0.03", "mlp-w0.03", "self-supervised"),
                ("MLP, meta-cost, w = 0.1", "mlp-w0.1", "self-supervised"),
                ("MLP, residual-sum objective", "mlp-residual-sum", "self-supervised"),
                ("CVAE, s = 0.05 (shipped)", None, "supervised"),
                ("CVAE, s = 0", "cvae-s0", "supervised")]


def variants() -> None:
    """The training variants of docs/learning/variants.sh: each network's planner at density 3.0
    on both roads, and its sampler's convergence (docs/learned_convergence.py); the shipped CVAE's
    row comes from the tables' cells and docs/figures/learned_convergence.json."""
    print("| network | four lanes: collisions, off-road, speed m/s [95 % CI] (n) | two lanes: the same | "
          "its samples with c_res <= 1e-2 after 50 iterations, with restarts (grid) | scenes covered, of 88 (grid) |")
    print("|---|---|---|---|---|")
    for label, prefix, sampler in VARIANT_ROWS:
        cells = []
        for lanes in (4, 2):
            if prefix is None:
                rs = [r for r in records(f"cpu-{lanes}-lane") if r["planner"] == sampler and r["density"] == 3.0]
            else:
                rs = _read(VARIANTS / f"{prefix}-{lanes}-lane" / "episodes.jsonl")
            cells.append(_outcome(rs))
        share, cover = _convergence(ROOT.parent / "figures" / "learned_convergence.json" if prefix is None
                                    else VARIANTS / f"convergence-{prefix}.json", sampler)
        print(f"| {label} | {cells[0]} | {cells[1]} | {share} | {cover} |")


RETRAIN = Path(__file__).resolve().parent / "learning" / "retrain"
#: (row label, directory prefix under RETRAIN, its weights description or None for the shipped MLP)
#: convergence: docs/learned_convergence.py's summary of the network's samples (the shipped MLP's is
#: docs/figures/learned_convergence.json)
RETRAIN_ROWS = [("shipped MLP (w = 0.01, 10 unrolled iterations)", "mlp-shipped", None),
                ("the shipped recipe retrained, seed 0", "mlp-seed0", "mlp-control-weights.json"),
                ("the shipped recipe retrained, seed 1", "mlp-seed1", "mlp-control-seed1-weights.json"),
                ("seed 0, 40 detached + 10 unrolled iterations", "mlp-detached40", "mlp-detached40-weights.json")]


def retrain() -> None:
    """docs/learning/retrain.sh: the MLP recipe retrained on data collected again, each network
    driven at density 3.0 on both roads beside grid on the same seeds and host (paired)."""
    import json

    print("| network | validation loss (selected step) | four lanes: collisions, off-road, speed m/s [95 % CI] (n) | "
          "speed - grid m/s [95 % CI] (pairs) | two lanes: collisions, off-road, speed | speed - grid | "
          "its samples with c_res <= 1e-2 after 50 iterations, with restarts (grid) | scenes covered, of 88 (grid) |")
    print("|---|---|---|---|---|---|---|---|")
    grid = {lanes: _read(RETRAIN / f"grid-{lanes}-lane" / "episodes.jsonl") for lanes in (4, 2)}
    for label, prefix, weights in RETRAIN_ROWS:
        cells = []
        for lanes in (4, 2):
            mine = _read(RETRAIN / f"{prefix}-{lanes}-lane" / "episodes.jsonl")
            cells.append(_outcome(mine))
            pair = _first_pair(mine, grid[lanes])
            cells.append(_speed_diff(pair) if pair else "-")
        meta = (Path(__file__).resolve().parents[1] / "diffproj" / "data" / "weights" / "mlp-cpu.json"
                if weights is None else RETRAIN / weights)
        selected = json.loads(meta.read_text())["selected"] if meta.exists() else None
        loss = "-" if selected is None else f"{selected['val_loss']:.2f} ({selected['step']})"
        share, cover = _convergence(ROOT.parent / "figures" / "learned_convergence.json" if weights is None
                                    else RETRAIN / f"convergence-{prefix}.json", "self-supervised")
        print(f"| {label} | {loss} | " + " | ".join(cells) + f" | {share} | {cover} |")
    for lanes in (4, 2):
        if grid[lanes]:
            (g,) = summarise(grid[lanes])
            print(f"\nGrid on the same seeds and host, {lanes} lanes: {g['collisions']}/{g['episodes']} collisions, "
                  f"{g['off_road_episodes']} off-road, {_speed(g)}.", end="")
    print()


GRID_SHARE = Path(__file__).resolve().parent / "learning" / "grid-share"
#: (row label, its episodes' directory prefix, the network-alone row's prefix or None, the sampler,
#: its convergence summary); directories under GRID_SHARE or, with "retrain/", under RETRAIN
GRID_SHARE_ROWS = [
    ("supervised (CVAE) alone", "supervised", None, "supervised", ROOT.parent / "figures" / "learned_convergence.json"),
    ("supervised, a tenth of the batch from the grid", "supervised-mixed", "supervised", "supervised",
     GRID_SHARE / "convergence.json"),
    ("self-supervised (MLP) alone", "retrain/mlp-shipped", None, "self-supervised",
     ROOT.parent / "figures" / "learned_convergence.json"),
    ("self-supervised, a tenth of the batch from the grid", "self-supervised-mixed", "retrain/mlp-shipped",
     "self-supervised", GRID_SHARE / "convergence.json"),
    ("supervised, half the batch from the grid", "supervised-half", "supervised", "supervised",
     GRID_SHARE / "convergence-half.json"),
    ("self-supervised, half the batch from the grid", "self-supervised-half", "retrain/mlp-shipped",
     "self-supervised", GRID_SHARE / "convergence-half.json")]
#: the share of the batch from the grid (``--grid-share``) and the grid rows it gives at batch 250,
#: of the mixed rows' directory prefixes
GRID_SHARES = {"supervised-mixed": (0.1, 24), "self-supervised-mixed": (0.1, 24),
               "supervised-half": (0.5, 119), "self-supervised-half": (0.5, 119)}


def _grid_share_run(prefix: str, lanes: int) -> list[dict]:
    base = RETRAIN / prefix.removeprefix("retrain/") if prefix.startswith("retrain/") else GRID_SHARE / prefix
    return _read(Path(f"{base}-{lanes}-lane") / "episodes.jsonl")


def _off_road_pairs(mine: list[dict], other: list[dict]) -> str:
    """Off-road episodes only in ``mine`` / only in ``other`` on the seeds both hold, with the
    exact McNemar p of those discordant pairs."""
    from diffproj.bench.report import discordant

    theirs = {r["seed"]: r for r in other}
    pairs = [(r, theirs[r["seed"]]) for r in mine if r["seed"] in theirs]
    if not pairs:
        return "-"
    only_a, only_b, _, p = discordant([a["off_road"] for a, _ in pairs], [b["off_road"] for _, b in pairs])
    return f"{only_a} / {only_b} ({p:.2g})"


def grid_share() -> None:
    """docs/learning/grid_share.sh: the learned samplers alone and mixed with the road-wide grid
    (``--grid-share 0.1``) at density 3.0 on both roads, paired with grid (docs/learning/retrain,
    the same host and seeds) and the mixed ones with the network alone."""
    print("| road | sampler | collisions, off-road, speed m/s [95 % CI] (n) | speed - grid m/s [95 % CI] (pairs) | "
          "speed - the network alone | off-road only mixed / only alone (McNemar p) |")
    print("|---|---|---|---|---|---|")
    for lanes in (4, 2):
        grid = _read(RETRAIN / f"grid-{lanes}-lane" / "episodes.jsonl")
        for label, prefix, alone, _, _ in GRID_SHARE_ROWS:
            mine = _grid_share_run(prefix, lanes)
            cells = [_outcome(mine)]
            other = _grid_share_run(alone, lanes) if alone else []
            for b in (grid, other):
                pair = _first_pair(mine, b)
                cells.append(_speed_diff(pair) if pair else "-")
            cells.append(_off_road_pairs(mine, other) if other else "-")
            print(f"| {lanes} lanes | {label} | " + " | ".join(cells) + " |")


SPREAD = Path(__file__).resolve().parent / "learning" / "spread"
#: the shared shifts (``--shift-std``, m/s and m) of the learned runs under SPREAD
SPREAD_SHIFT = (5.0, 4.0)
#: (planner, its shifted runs' directory prefix under SPREAD, the same network's runs without
#: shifts on the same host: docs/learning/retrain for the MLP, docs/learning/grid-share for the CVAE)
SPREAD_ROWS = [("self-supervised", "self-supervised-shift", RETRAIN / "mlp-shipped"),
               ("supervised", "supervised-shift", GRID_SHARE / "supervised")]


def _spread_grid(lanes: int) -> list[dict]:
    """Grid on this table's host and seeds: densities 1.5 and 2.5 under SPREAD, 3.0 the retrain
    table's (docs/learning/retrain)."""
    return _read(SPREAD / f"grid-{lanes}-lane" / "episodes.jsonl") + [
        r for r in _read(RETRAIN / f"grid-{lanes}-lane" / "episodes.jsonl") if r["density"] == 3.0]


def spread() -> None:
    """docs/learning/spread.sh: the shipped networks with shared speed and lateral shifts
    (``--shift-std 5,4``), the MLP on both roads and three densities, the CVAE at 3.0, paired
    with grid on the same host and seeds and at density 3.0 with the same network without
    shifts (same host)."""
    print("| road | planner | density | with shifts: collisions, off-road, speed m/s [95 % CI] (n) | grid: the same | "
          "collided only with shifts / only grid (McNemar p) | speed with shifts - grid m/s [95 % CI] (pairs) | "
          "off-road only with shifts / only grid (McNemar p) | speed with shifts - without (pairs) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for lanes in (4, 2):
        grid_all = _spread_grid(lanes)
        for planner, prefix, without in SPREAD_ROWS:
            mine_all = _read(SPREAD / f"{prefix}-{lanes}-lane" / "episodes.jsonl")
            alone_all = _read(Path(f"{without}-{lanes}-lane") / "episodes.jsonl")
            for density in (1.5, 2.5, 3.0):
                mine, grid, alone = ([r for r in rs if r["density"] == density]
                                     for rs in (mine_all, grid_all, alone_all))
                if not mine:
                    continue
                cells = [_outcome(mine), _outcome(grid)]
                p = _first_pair(mine, grid)
                cells += [f"{p['only_a']} / {p['only_b']} ({p['mcnemar_exact_p']:.2g})", _speed_diff(p)] if p else ["-", "-"]
                cells.append(_off_road_pairs(mine, grid) if grid else "-")
                against = _first_pair(mine, alone)
                cells.append(_speed_diff(against) if against else "-")
                print(f"| {lanes} lanes | {planner} | {density} | " + " | ".join(cells) + " |")


#: the kinds of a driven plan's sample (``sample_kind`` in the records), in the table's order
DRIVEN_KINDS = ("sampler", "grid", "safety-follow", "safety-slower", "safety-stop", "warm")


def grid_share_kinds() -> None:
    """Which rows of the batch the grid planner and the learned samplers (alone and mixed) drove at
    density 3.0: the kind of the driven plan's sample (``sample_kind``) over the planned steps that
    drove a plan, and the steps that braked instead."""
    print("| road | planner | planned steps | driven from the planner's own samples / the grid's rows / "
          "safety-follow / safety-slower / safety-stop / the warm start | braked |")
    print("|---|---|---|---|---|")
    for lanes in (4, 2):
        rows = [("grid", _read(RETRAIN / f"grid-{lanes}-lane" / "episodes.jsonl"))]
        rows += [(label, _grid_share_run(prefix, lanes)) for label, prefix, _, _, _ in GRID_SHARE_ROWS]
        for label, rs in rows:
            if not rs or any("sample_kind" not in r for r in rs):
                print(f"| {lanes} lanes | {label} | - | - | - |")
                continue
            kinds = collections.Counter(k for r in rs for k, c in zip(r["sample_kind"], r["choice"]) if c == "plan")
            planned = sum(len(r["choice"]) for r in rs)
            braked = sum(c == "brake" for r in rs for c in r["choice"])
            unknown = set(kinds) - set(DRIVEN_KINDS)
            if unknown:
                raise ValueError(f"{label}, {lanes} lanes: unknown sample kinds {sorted(unknown)}")
            driven = " / ".join(f"{100 * kinds.get(k, 0) / planned:.1f} %" for k in DRIVEN_KINDS)
            print(f"| {lanes} lanes | {label} | {planned} | {driven} | {100 * braked / planned:.1f} % |")


def grid_share_convergence() -> None:
    """Each sampler's convergence (docs/learned_convergence.py), alone and mixed: the share of
    samples with c_res <= 1e-2 and the scenes covered after 25 / 50 / 100 iterations with restarts."""
    import json

    print("| sampler | samples with c_res <= 1e-2 after 25 / 50 / 100 iterations, with restarts | "
          "scenes with a feasible sample after 25 / 50 / 100, of 88 |")
    print("|---|---|---|")
    stored = {}
    for label, prefix, _, sampler, path in [("grid", None, None, "grid", GRID_SHARE_ROWS[0][4])] + GRID_SHARE_ROWS:
        if not path.exists():
            print(f"| {label} | - | - |")
            continue
        summary = stored.setdefault(path, json.loads(path.read_text())["summary"])[sampler]
        cells = [summary[f"restarts/{k}"] for k in (25, 50, 100)]
        print(f"| {label} | " + " / ".join(f"{100 * c['share']:.1f} %" for c in cells) + " | "
              + " / ".join(str(c["covered_scenes"]) for c in cells) + " |")


def study() -> None:
    variants = [("shipped (braking, collision margin 0.6 m, longitudinal margin 2 m, headway 1 s, clearance 1.5 m, "
                 "approach slots)", None),
                ("prediction: constant velocity", "constant-velocity"), ("prediction: lane-following", "lane-following"),
                ("prediction: braking + lane-following", "braking-lane"), ("longitudinal margin 0 m", "margin-0"),
                ("longitudinal margin 4 m", "margin-4"), ("no headway", "headway-0"), ("no clearance preference", "clearance-0"),
                ("obstacle slots: nearest now", "distance-slots")]
    print("| setting (one change from the shipped step) | four lanes: collisions, speed m/s | "
          "two lanes: collisions, speed m/s |")
    print("|---|---|---|")
    for label, name in variants:
        cells = []
        for lanes in (4, 2):
            if name is None:
                rs = [r for r in records(f"cpu-{lanes}-lane") if r["planner"] == "grid" and r["density"] == 3.0
                      and r["seed"] < 20]
            else:
                rs = records(f"step-study/{name}-{lanes}-lane")
            row = summarise(rs)
            if not row:
                cells.append("-")
                continue
            (r,) = row
            cells.append(f"{r['collisions']}/{r['episodes']}, {_speed(r)}")
        print(f"| {label} | {cells[0]} | {cells[1]} |")


def study_margin() -> None:
    """Grid with the shipped collision margin 0.6 m (the tables' cells) against 0.3 m, every
    cell of both roads that the study has run, paired on the same seeds."""
    print("| road | planner | density | margin 0.6 m (shipped): collisions [95 % CI] | 0.3 m | off-road 0.6 / 0.3 | "
          "speed m/s 0.6 [95 % CI] (n) | 0.3 m | collided: 0.6 / 0.3, only 0.6 / only 0.3 (McNemar p) | "
          "speed 0.6 - 0.3 m/s [95 % CI] (n) | collision causes (0.3 m) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    from scipy.stats import binomtest

    for lanes in (4, 2):
        pooled = collections.Counter()
        for planner in ("grid",):
            variant = records(f"step-study/margin-0.3-{planner}-{lanes}-lane")
            shipped_all = [r for r in records(f"cpu-{lanes}-lane") if r["planner"] == planner]
            for density in (1.5, 2.5, 3.0):
                rs = [r for r in variant if r["density"] == density]
                if not rs:
                    continue
                seeds = {r["seed"] for r in rs}
                base = [r for r in shipped_all if r["density"] == density and r["seed"] in seeds]
                if not base:
                    continue
                (r,) = summarise(rs)
                (b,) = summarise(base)
                (p,) = paired_rows(base, rs)
                pair = (f"{p['collided_a']} / {p['collided_b']}, {p['only_a']} / {p['only_b']} "
                        f"({p['mcnemar_exact_p']:.2g})")
                print(f"| {lanes} lanes | {planner} | {density} | "
                      f"{_rate(b['collisions'], b['episodes'], b['collision_ci_low'], b['collision_ci_high'])} | "
                      f"{_rate(r['collisions'], r['episodes'], r['collision_ci_low'], r['collision_ci_high'])} | "
                      f"{b['off_road_episodes']} / {r['off_road_episodes']} of {r['episodes']} | {_speed(b)} | {_speed(r)} | "
                      f"{pair} | {_speed_diff(p)} | {_causes(r)} |")
                pooled.update(episodes=r["episodes"], a=p["collided_a"], b=p["collided_b"], only_a=p["only_a"],
                              only_b=p["only_b"])
        if pooled["episodes"]:
            discordant = pooled["only_a"] + pooled["only_b"]
            pval = float(binomtest(pooled["only_a"], discordant, 0.5).pvalue) if discordant else 1.0
            print(f"| {lanes} lanes | grid, the cells above pooled | - | {pooled['a']}/{pooled['episodes']} | "
                  f"{pooled['b']}/{pooled['episodes']} | - | - | - | {pooled['a']} / {pooled['b']}, {pooled['only_a']} / "
                  f"{pooled['only_b']} ({pval:.2g}) | - | - |")


def sweep() -> None:
    print("| batch x iterations | collisions [95 % CI] | speed m/s [95 % CI] (n) | steps driving c_res > 0.01 (%) | "
          "plan ms median / p95 (one core) | planning s per episode (75 steps) |")
    print("|---|---|---|---|---|---|")
    sources = [("250 x 50", [r for r in records("cpu-2-lane") if r["planner"] == "grid" and r["density"] == 3.0]),
               ("1000 x 50", records("preset-sweep/grid-1000x50")), ("1000 x 100", records("preset-sweep/grid-1000x100"))]
    for label, rs in sources:
        row = summarise(rs)
        if not row:
            print(f"| {label} | - | - | - | - | - |")
            continue
        (r,) = row
        full = [x for x in rs if x["steps"] == x["planned_steps"]]
        wall = sum(sum(x["timing"]["plan_ms"]) for x in full) / max(1, len(full)) / 1000.0
        print(f"| {label} | {_rate(r['collisions'], r['episodes'], r['collision_ci_low'], r['collision_ci_high'])} | "
              f"{_speed(r)} | {_steps(r)} | {r['plan_ms_median']:.0f} / {r['plan_ms_p95']:.0f} | {wall:.0f} |")


def penalty() -> None:
    """Grid at batch 1000 x 100 with ProjectionConfig's penalties (100) against the paper
    preset's (500 on the collision and acceleration residuals), paired on the same seeds."""
    print("| road, density | penalties | collisions [95 % CI] | off-road | speed m/s [95 % CI] (n) | steps driving "
          "c_res > 0.01 (%): all / outside infeasible starts / with a feasible sample | plan ms median / p95 | "
          "collided: 500 / 100, only 500 / only 100 (McNemar p) | speed 500 - 100 m/s [95 % CI] (pairs) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for lanes, density in ((2, 3.0), (4, 2.5)):
        base, paper = records(f"penalty-study/rho-100-{lanes}-lane"), records(f"penalty-study/rho-500-{lanes}-lane")
        seeds = {r["seed"] for r in base} & {r["seed"] for r in paper}
        base, paper = ([r for r in rs if r["seed"] in seeds] for rs in (base, paper))
        if not seeds:
            continue
        (p,) = paired_rows(paper, base)
        pair = f"{p['collided_a']} / {p['collided_b']}, {p['only_a']} / {p['only_b']} ({p['mcnemar_exact_p']:.2g})"
        for label, rs in (("100 (ProjectionConfig's)", base), ("500 (paper preset)", paper)):
            (r,) = summarise(rs)
            print(f"| {lanes} lanes, {density} | {label} | "
                  f"{_rate(r['collisions'], r['episodes'], r['collision_ci_low'], r['collision_ci_high'])} | "
                  f"{r['off_road_episodes']} | {_speed(r)} | {_steps(r)} | "
                  f"{r['plan_ms_median']:.0f} / {r['plan_ms_p95']:.0f} | "
                  f"{pair if rs is paper else '-'} | {_speed_diff(p) if rs is paper else '-'} |")


def forensic(suffix: str, planners=("grid", "batch", "supervised", "self-supervised", "mppi")) -> None:
    """Collisions by category per road and planner (all densities), and the planning steps that
    drove a plan known to collide, of the runs ``cpu-{4,2}-lane{suffix}``."""
    print("| road | planner | collisions | " + " | ".join(SHORT[c] for c in CATEGORIES) +
          " | steps driving c_res > 0.01: all / outside infeasible starts / with a feasible sample |")
    print("|---|---|---|" + "---|" * len(CATEGORIES) + "---|")
    for lanes in (4, 2):
        rs = records(f"cpu-{lanes}-lane{suffix}")
        for name in planners:
            mine = [r for r in rs if r["planner"] == name]
            if not mine:
                continue
            cats = collections.Counter()
            for c in _categories(mine).values():
                cats.update(c)
            steps = summarise([r | {"density": 0.0} for r in mine])[0]
            n = steps["planned_steps"]
            feasible = steps["driven_infeasible_with_feasible_sample"]
            share = (f"{steps['driven_infeasible_steps']} / {steps['driven_infeasible_outside_starts']} / "
                     f"{'-' if feasible is None else feasible} of {n}")
            print(f"| {lanes} lanes | {name} | {sum(r['collided'] for r in mine)} of {len(mine)} | "
                  + " | ".join(str(cats.get(c, 0)) for c in CATEGORIES) + f" | {share} |")


SECTIONS = {"forensic-published": lambda: forensic("-published"), "forensic-safe": lambda: forensic(""),"main-4": lambda: main_table(4), "main-2": lambda: main_table(2), "criteria-4": lambda: criteria(4),
            "criteria-2": lambda: criteria(2), "paired-4": lambda: paired(4), "paired-2": lambda: paired(2),
            "learned-4": lambda: learned_vs_grid(4), "learned-2": lambda: learned_vs_grid(2), "study": study,
            "learned-100-4": lambda: learned_100(4), "learned-100-2": lambda: learned_100(2),
            "iterations": iterations_table, "ablation": ablation, "variants": variants, "retrain": retrain,
            "study-margin": study_margin, "grid-share": grid_share,
            "grid-share-convergence": grid_share_convergence, "grid-share-kinds": grid_share_kinds,
            "spread": spread, "sweep": sweep, "penalty": penalty}


DOCS = (Path(__file__).resolve().parent / "driving.md", Path(__file__).resolve().parent / "results.md")


def render(name: str) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        SECTIONS[name]()
    return buf.getvalue()


def _split(text: str, name: str) -> tuple[str, str, str] | None:
    """(head, the block between ``<!-- BEGIN name -->`` and ``<!-- END name -->``, tail) of
    ``text``, the markers kept in head and tail; None when ``text`` has no such block."""
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    if begin not in text:
        return None
    head, rest = text.split(begin, 1)
    block, tail = rest.split(end, 1)
    return head + begin, block, end + tail


def stale(paths=DOCS) -> list[str]:
    """The ``file:section`` blocks whose text is not what the records give now."""
    out = []
    for path in paths:
        text = path.read_text()
        for name in SECTIONS:
            parts = _split(text, name)
            if parts is not None and parts[1] != "\n" + render(name):
                out.append(f"{path.name}:{name}")
    return out


def write(paths=DOCS) -> list[str]:
    """Replace the block between ``<!-- BEGIN name -->`` and ``<!-- END name -->`` in the docs
    with the section ``name`` (each section at most once per file); returns those written."""
    done = []
    for path in paths:
        text = path.read_text()
        for name in SECTIONS:
            parts = _split(text, name)
            if parts is None:
                continue
            text = parts[0] + "\n" + render(name) + parts[2]
            done.append(f"{path.name}:{name}")
        path.write_text(text)
    return done


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--section", choices=sorted(SECTIONS), action="append")
    ap.add_argument("--write", action="store_true", help="write the tables into docs/driving.md and docs/results.md "
                                                         "between their BEGIN / END markers")
    args = ap.parse_args()
    if args.write:
        print("\n".join(write()))
        return
    for name in args.section or list(SECTIONS):
        print(f"<!-- {name} -->")
        print(render(name))


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    main()
