"""Print the markdown tables of docs/results.md from the benchmark summaries.

    python docs/results_tables.py

Reads docs/driving/cpu-four-lane, cpu-iter25 and cpu-iter75 (written by the `diffproj bench`
commands listed in docs/results.md) and prints the comparison table and the iterations table.
"""

from __future__ import annotations

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parent / "driving"
ORDER = ["supervised", "self-supervised", "grid", "batch", "mppi", "supervised-noproj", "self-supervised-noproj"]


def load(name: str) -> list[dict]:
    path = ROOT / name / "summary.json"
    return json.loads(path.read_text()) if path.exists() else []


def cell(r: dict) -> str:
    speed = "-" if r["mean_speed"] is None else f"{r['mean_speed']:.2f} ± {r['speed_std']:.2f}"
    return f"{r['collisions']}/{r['episodes']} ({100 * r['collision_rate']:.0f} %) | {speed} | {100 * r['off_road_rate']:.0f} %"


def main() -> None:
    rows = load("cpu-four-lane")
    print("| planner | density | collisions | speed, collision-free (m/s) | off-road | plan ms median |")
    print("|---|---|---|---|---|---|")
    for name in ORDER:
        for r in sorted((r for r in rows if r["planner"] == name), key=lambda r: r["density"]):
            print(f"| {name} | {r['density']} | {cell(r)} | {r['plan_ms_median']:.0f} |")
    print()
    print("| planner | iterations | collisions | speed, collision-free (m/s) | off-road |")
    print("|---|---|---|---|---|")
    sources = {25: load("cpu-iter25"), 50: [r for r in rows if r["density"] == 2.5], 75: load("cpu-iter75")}
    for name in ("supervised", "self-supervised", "grid"):
        for it, rs in sources.items():
            for r in rs:
                if r["planner"] == name and r["density"] == 2.5:
                    print(f"| {name} | {it} | {cell(r)} |")


if __name__ == "__main__":
    main()
