"""Print the markdown tables of docs/results.md from the benchmark records.

    python docs/results_tables.py

Reads the episodes that the `diffproj bench` commands in docs/results.md write:
docs/driving/cpu-four-lane-50 (every planner, 50 iterations), cpu-iter25-50 and
cpu-iter75-50 (Table I, density 3.0). Cells that are missing or still running are printed
with the episodes they have. Intervals are 95 % Wilson intervals for rates and t intervals
for mean speeds (``diffproj.bench.summary``); the paired comparison with Grid uses the same
seeds and the exact McNemar test of ``diffproj report A B``.
"""

from __future__ import annotations

from pathlib import Path

from diffproj.bench.records import read_records
from diffproj.bench.report import paired_rows
from diffproj.bench.summary import summarise

ROOT = Path(__file__).resolve().parent / "driving"
ORDER = ["supervised", "self-supervised", "supervised-noproj", "self-supervised-noproj", "grid", "batch", "mppi"]
LEARNED = ["supervised", "self-supervised", "supervised-noproj", "self-supervised-noproj"]


def records(name: str) -> list[dict]:
    path = ROOT / name / "episodes.jsonl"
    return [r for r in read_records(path) if r["lanes"] == 4] if path.exists() else []


def _rate(k: int, n: int, low: float, high: float) -> str:
    return f"{k}/{n} ({100 * k / n:.0f} %) [{100 * low:.0f}, {100 * high:.0f}]"


def cell(r: dict) -> str:
    if r["mean_speed"] is None:
        speed = "-"
    elif r["speed_ci_low"] is None:  # one collision-free episode: no interval
        speed = f"{r['mean_speed']:.2f}"
    else:
        speed = f"{r['mean_speed']:.2f} [{r['speed_ci_low']:.2f}, {r['speed_ci_high']:.2f}]"
    return (f"{_rate(r['collisions'], r['episodes'], r['collision_ci_low'], r['collision_ci_high'])} | {speed} | "
            f"{_rate(r['off_road_episodes'], r['episodes'], r['off_road_ci_low'], r['off_road_ci_high'])}")


def _paired(a: list[dict], grid: list[dict]) -> list[dict]:
    """``paired_rows`` of a against Grid, without the cells that share no seed."""
    return [p for p in paired_rows(a, grid) if p["paired_episodes"]]


def _find(rows: list[dict], planner: str, density: float) -> dict | None:
    return next((r for r in rows if r["planner"] == planner and r["density"] == density), None)


def main() -> None:
    main_records = records("cpu-four-lane-50")
    rows = summarise(main_records)
    print("| planner | density | collisions [95 % CI] | speed, collision-free (m/s) [95 % CI] | off-road [95 % CI] "
          "| plan ms median |")
    print("|---|---|---|---|---|---|")
    for name in ORDER:
        for r in sorted((r for r in rows if r["planner"] == name), key=lambda r: r["density"]):
            print(f"| {name} | {r['density']} | {cell(r)} | {r['plan_ms_median']:.0f} |")
    print()
    print("Paired with Grid on the same seeds (exact McNemar p of the discordant episodes):")
    print()
    print("| planner | density | episodes | collided: planner / grid | only planner | only grid | McNemar p |")
    print("|---|---|---|---|---|---|---|")
    grid = [r for r in main_records if r["planner"] == "grid"]
    for name in LEARNED + ["batch", "mppi"]:
        mine = [r for r in main_records if r["planner"] == name]
        if not mine:
            continue
        for p in _paired(mine, grid):
            print(f"| {name} | {p['density']} | {p['paired_episodes']} | {p['collided_a']} / {p['collided_b']} | "
                  f"{p['only_a']} | {p['only_b']} | {p['mcnemar_exact_p']:.3g} |")
    print()
    print("The MLP with and without the lane-keeping term (self-supervised; Grid for reference):")
    print()
    print("| planner | density | collisions [95 % CI] | speed, collision-free (m/s) [95 % CI] | off-road [95 % CI] "
          "| brake-fallback steps per episode |")
    print("|---|---|---|---|---|---|")
    lane_records = records("cpu-four-lane-50-mlp-lane")
    lane = {r["density"]: r for r in summarise(lane_records)}
    for density in sorted(lane):
        for label, r in (("self-supervised, no lane term", _find(rows, "self-supervised", density)),
                         ("self-supervised, lane term", lane[density]), ("grid", _find(rows, "grid", density))):
            if r is not None:
                print(f"| {label} | {density} | {cell(r)} | {r['brake_fallback_steps_mean']:.1f} |")
    for p in _paired(lane_records, grid):
        print(f"\nlane-term MLP against Grid, density {p['density']}: collided {p['collided_a']} / {p['collided_b']} "
              f"of {p['paired_episodes']}, McNemar p = {p['mcnemar_exact_p']:.3g}")
    print()
    print("| planner | iterations | collisions [95 % CI] | speed, collision-free (m/s) [95 % CI] | off-road [95 % CI] |")
    print("|---|---|---|---|---|")
    sources = {25: summarise(records("cpu-iter25-50")), 50: rows, 75: summarise(records("cpu-iter75-50"))}
    for name in ("supervised", "self-supervised", "grid"):
        for it, rs in sources.items():
            for r in rs:
                if r["planner"] == name and r["density"] == 3.0:
                    print(f"| {name} | {it} | {cell(r)} |")


if __name__ == "__main__":
    main()
