"""``diffproj report DIR``: the paper's Fig. 5 from a benchmark directory's episode records.

Fig. 5 is a 2 x 2 grid: rows are the collision rate (%) and the mean speed (m/s); columns
are the two-lane and the four-lane road; the x axis is the traffic density and each planner
is one bar series. Collision bars carry their Wilson 95 % interval and their count. The
speed of a group is the mean over its collision-free episodes of each episode's mean speed,
with its 95 % t-interval as the error bar (the same definitions as ``summary.py``): crashed
episodes are left out, never counted as 0 m/s, and a group whose episodes all crashed gets
no speed bar but an "all crashed" note.

``compare_runs(A, B)`` (``diffproj report A B``) pairs two runs episode by episode on the same
(lanes, density, seed): per cell, how many episodes only A / only B collided, with the exact
McNemar p-value (two-sided binomial test of the discordant pairs at 1/2), and the paired
difference of mean speed over episodes both finished without collision.

Written next to the records (or to ``out``): ``fig5.png``, ``fig5.json`` (every plotted
number) and ``speed_traces.png`` (speed over time of every episode).
"""

from __future__ import annotations

import io
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..io import atomic_write_bytes, atomic_write_json
from .records import read_records
from .summary import outcome_stats

RECORDS_NAME = "episodes.jsonl"
FIG5_LANES = (2, 4)  # the paper's two columns; other lane counts get extra columns
_PLANNER_ORDER = ("grid", "batch", "mppi", "supervised", "self-supervised")
_LANE_WORDS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six"}
_REQUIRED = {"planner": str, "lanes": int, "density": (int, float), "collided": bool, "mean_speed": (int, float)}


def _records_path(path: str | Path) -> Path:
    path = Path(path)
    return path / RECORDS_NAME if path.is_dir() else path


def records_dir(path: str | Path) -> Path:
    """The directory that holds the records ``path`` names (a directory or its ``episodes.jsonl``)."""
    return _records_path(path).parent


def load_records(path: str | Path) -> list[dict[str, Any]]:
    """The episode records in ``path`` (``episodes.jsonl``, or a directory holding one).

    A torn last line (an interrupted append) is skipped with a warning on stderr; a line
    before the last that is not a JSON object raises ``ValueError`` naming its line number.
    A missing file raises ``FileNotFoundError``.
    """
    path = _records_path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no episode records at {path} (run `diffproj bench --out DIR` first)")
    return read_records(path, repair=False)


def _save_figure(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    atomic_write_bytes(path, buf.getvalue())


def _check_record(i: int, r: dict[str, Any]) -> None:
    where = f"episode record {i + 1}"
    for key, kind in _REQUIRED.items():
        if key not in r:
            raise ValueError(f"{where} has no {key!r} entry")
        value = r[key]
        if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
            raise ValueError(f"{where}: {key!r} has the wrong type ({type(value).__name__}: {value!r})")
    for key in ("density", "mean_speed"):
        if not math.isfinite(float(r[key])):
            raise ValueError(f"{where}: {key!r} is not finite ({r[key]!r})")


def _planner_sort_key(name: str) -> tuple:
    base = name.split(" [")[0]
    return (_PLANNER_ORDER.index(base) if base in _PLANNER_ORDER else len(_PLANNER_ORDER), name)


def _lane_label(lanes: int) -> str:
    return f"{_LANE_WORDS.get(lanes, str(lanes))}-lane"


def _prepare(records: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[str], int]:
    """Checked records with a ``_series`` label, deduplicated; (records, notes, dropped)."""
    for i, r in enumerate(records):
        _check_record(i, r)
    presets = sorted({str(r.get("preset", "?")) for r in records})
    notes: list[str] = []
    mixed = len(presets) > 1
    if mixed:
        notes.append(f"records from several presets ({', '.join(presets)}): one series per planner and preset")
    latest: dict[tuple, dict[str, Any]] = {}
    for r in records:
        series = f"{r['planner']} [{r.get('preset', '?')}]" if mixed else r["planner"]
        key = (series, int(r["lanes"]), float(r["density"]), r.get("seed"))
        latest[key] = dict(r, _series=series)  # a repeated episode: the last record wins
    dropped = len(records) - len(latest)
    if dropped:
        notes.append(f"{dropped} repeated episode record(s) (same planner, lanes, density and seed): "
                     "the last of each was used")
    return list(latest.values()), notes, dropped


def _group_stats(series: str, lanes: int, density: float, rs: list[dict[str, Any]]) -> dict[str, Any]:
    stats = outcome_stats(rs)
    row: dict[str, Any] = {
        "planner": series, "lanes": lanes, "density": density, "episodes": stats["episodes"],
        "collisions": stats["collisions"],
        "collision_rate_pct": 100.0 * stats["collisions"] / stats["episodes"],
        "collision_ci_pct": [100.0 * v for v in stats["collision_ci"]],
        "off_road_episodes": stats["off_road_episodes"],
        "off_road_ci_pct": [100.0 * v for v in stats["off_road_ci"]],
        "collision_free_episodes": stats["speed_episodes"],
        "mean_speed": stats["mean_speed"],
        "speed_std": stats["speed_std"],
        "speed_ci": list(stats["speed_ci"]),
        "causes": stats["causes"],
        "seeds": sorted(int(r["seed"]) for r in rs if isinstance(r.get("seed"), int)),
        "note": None if stats["speed_episodes"] else "all episodes crashed: no speed plotted",
    }
    return row


def _figure_data(records: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[str]]:
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["_series"], int(r["lanes"]), float(r["density"])), []).append(r)
    rows = [_group_stats(s, lanes, d, rs) for (s, lanes, d), rs in groups.items()]
    rows.sort(key=lambda row: (row["lanes"], row["density"], _planner_sort_key(row["planner"])))
    lanes_present = sorted({row["lanes"] for row in rows})
    column_lanes = list(FIG5_LANES) + [n for n in lanes_present if n not in FIG5_LANES]
    columns = []
    for lanes in column_lanes:
        mine = [row for row in rows if row["lanes"] == lanes]
        columns.append({"lanes": lanes, "label": _lane_label(lanes),
                        "densities": sorted({row["density"] for row in mine}),
                        "episodes": sum(row["episodes"] for row in mine),
                        "note": None if mine else "no records"})
    planners = sorted({row["planner"] for row in rows}, key=_planner_sort_key)
    return rows, columns, planners


def _draw_fig5(rows, columns, planners, title: str):
    from matplotlib.figure import Figure

    ncol = len(columns)
    fig = Figure(figsize=(5.2 * ncol, 7.0), layout="constrained")
    axes = fig.subplots(2, ncol, squeeze=False)
    colours = {p: f"C{i % 10}" for i, p in enumerate(planners)}
    width = 0.8 / max(1, len(planners))
    top = max((r["collision_ci_pct"][1] for r in rows), default=0.0)
    rate_limit = min(112.0, max(10.0, 1.15 * top + 5.0))  # one scale for all columns; room for the labels
    handles = {}
    for c, col in enumerate(columns):
        ax_col, ax_spd = axes[0, c], axes[1, c]
        ax_col.set_title(f"{col['label']} road")
        ax_spd.set_xlabel("traffic density")
        if c == 0:
            ax_col.set_ylabel("collision rate (%)")
            ax_spd.set_ylabel("mean speed, collision-free episodes (m/s)")
        if col["note"]:
            for ax in (ax_col, ax_spd):
                ax.text(0.5, 0.5, col["note"], transform=ax.transAxes, ha="center", va="center",
                        fontsize=12, color="0.4")
                ax.set_xticks([])
                ax.set_yticks([])
            continue
        densities = col["densities"]
        x = np.arange(len(densities))
        for j, planner in enumerate(planners):
            offset = (j - (len(planners) - 1) / 2) * width
            for k, d in enumerate(densities):
                row = next((r for r in rows if r["lanes"] == col["lanes"] and r["density"] == d
                            and r["planner"] == planner), None)
                if row is None:
                    continue
                xk = x[k] + offset
                rate, (low, high) = row["collision_rate_pct"], row["collision_ci_pct"]
                bar = ax_col.bar(xk, rate, width * 0.9, color=colours[planner],
                                 yerr=[[rate - low], [high - rate]], capsize=3, error_kw={"elinewidth": 1})
                handles.setdefault(planner, bar)
                ax_col.text(xk, high, f"{row['collisions']}/{row['episodes']}",
                            ha="center", va="bottom", fontsize=7)
                if row["mean_speed"] is None:
                    ax_spd.text(xk, 0.0, "all\ncrashed", ha="center", va="bottom", fontsize=7,
                                color=colours[planner], rotation=90)
                else:
                    mean, (low, high) = row["mean_speed"], row["speed_ci"]
                    err = [[0.0], [0.0]] if low is None else [[mean - low], [high - mean]]
                    ax_spd.bar(xk, mean, width * 0.9, color=colours[planner],
                               yerr=err, capsize=3, error_kw={"elinewidth": 1})
                    ax_spd.text(xk, mean if high is None else high, f"n={row['collision_free_episodes']}",
                                ha="center", va="bottom", fontsize=6)
        ax_col.set_ylim(0.0, rate_limit)
        for ax in (ax_col, ax_spd):
            ax.set_xticks(x, [f"{d:g}" for d in densities])
            ax.set_xlim(-0.6, len(densities) - 0.4)
            ax.grid(axis="y", alpha=0.3)
    if handles:
        fig.legend([handles[p] for p in planners if p in handles], [p for p in planners if p in handles],
                   loc="outside lower center", ncol=min(len(planners), 6), frameon=False)
    fig.suptitle(title)
    return fig


def _draw_speed_traces(records: list[dict[str, Any]], planners: list[str], columns, title: str):
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    nrow, ncol = max(1, len(planners)), len(columns)
    fig = Figure(figsize=(4.6 * ncol, 2.4 * nrow + 1.0), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False, sharey=True)
    densities = sorted({float(r["density"]) for r in records})
    cmap_values = np.linspace(0.15, 0.9, max(1, len(densities)))
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    colour = {d: cmap(v) for d, v in zip(densities, cmap_values)}
    for c, col in enumerate(columns):
        axes[0, c].set_title(f"{col['label']} road")
        axes[-1, c].set_xlabel("time (s)")
        for i in range(nrow):
            ax = axes[i, c]
            planner = planners[i] if planners else None
            if c == 0:
                ax.set_ylabel(f"{planner}\nspeed (m/s)" if planner else "speed (m/s)")
            mine = [r for r in records if int(r["lanes"]) == col["lanes"] and r["_series"] == planner
                    and isinstance(r.get("speed"), list) and r["speed"]]
            if not mine:
                ax.text(0.5, 0.5, "no records", transform=ax.transAxes, ha="center", va="center", color="0.4")
                continue
            for r in sorted(mine, key=lambda r: (float(r["density"]), r.get("seed", 0))):
                v = np.asarray(r["speed"], dtype=float)
                steps = len(v)
                dt = float(r["sim_time_s"]) / steps if r.get("sim_time_s") else 1.0
                t = dt * np.arange(1, steps + 1)
                ax.plot(t, v, lw=0.8, alpha=0.7, color=colour[float(r["density"])])
                if r["collided"]:
                    ax.plot(t[-1], v[-1], marker="x", color="red", ms=6, mew=1.5)
            ax.grid(alpha=0.3)
    handles = [Line2D([], [], color=colour[d], lw=2) for d in densities]
    labels = [f"density {d:g}" for d in densities]
    handles.append(Line2D([], [], color="red", marker="x", ls="none"))
    labels.append("collision")
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 6), frameon=False)
    fig.suptitle(title)
    return fig


def make_report(directory: str | Path, out: str | Path | None = None) -> list[Path]:
    """Fig. 5 (``fig5.png`` + ``fig5.json``) and ``speed_traces.png`` from ``directory``'s
    ``episodes.jsonl``, written to ``out`` (default: ``directory``); returns the paths."""
    directory = Path(directory)
    source = _records_path(directory)
    out = Path(out) if out is not None else (directory if directory.is_dir() else directory.parent)
    records, notes, dropped = _prepare(load_records(source))
    if not records:
        raise ValueError(f"{source} holds no episode records")
    rows, columns, planners = _figure_data(records)
    for col in columns:
        if col["note"]:
            notes.append(f"{col['label']} road: no records")
    for row in rows:
        if row["note"]:
            notes.append(f"{row['planner']}, {_lane_label(row['lanes'])}, density {row['density']:g}: {row['note']}")
    presets = sorted({str(r.get("preset", "?")) for r in records})
    title = f"Fig. 5: {len(records)} episodes, preset {', '.join(presets)}"

    out.mkdir(parents=True, exist_ok=True)
    fig5_png, fig5_json, traces_png = out / "fig5.png", out / "fig5.json", out / "speed_traces.png"
    _save_figure(_draw_fig5(rows, columns, planners, title), fig5_png)
    atomic_write_json(fig5_json, {
        "source": str(source),
        "episodes": len(records),
        "repeated_records_dropped": dropped,
        "presets": presets,
        "planners": planners,
        "collision_rate": "collided episodes / episodes, in %; error bar = Wilson 95 % interval "
                          "(collision_ci_pct); bar label = collisions/episodes",
        "speed": "mean over collision-free episodes of each episode's mean speed (m/s); error bar = "
                 "95 % Student-t interval of that mean (speed_ci); speed_std = standard deviation (ddof=0); "
                 "crashed episodes excluded; label n = collision-free episodes",
        "columns": columns,
        "groups": rows,
        "notes": notes,
    })
    _save_figure(_draw_speed_traces(records, planners, columns, "speed of every episode (x: collision)"),
                 traces_png)
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    return [fig5_png, fig5_json, traces_png]


def _pairing(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """Which planner of run A is compared with which of run B: the same names where they share
    any, else the single planner of each."""
    pa, pb = sorted({r["planner"] for r in a}), sorted({r["planner"] for r in b})
    shared = [p for p in pa if p in pb]
    if shared:
        return [(p, p) for p in shared]
    if len(pa) == 1 and len(pb) == 1:
        return [(pa[0], pb[0])]
    raise ValueError(f"cannot pair the runs: A has planners {pa}, B has {pb} (no shared name, not one each)")


def discordant(flags_a, flags_b) -> tuple[int, int, int, float]:
    """(only a, only b, both, exact McNemar p) of paired outcomes ``flags_a``, ``flags_b`` (bools,
    one per pair): the two-sided binomial test of only-a in the discordant pairs at 1/2."""
    from scipy.stats import binomtest

    pairs = list(zip(flags_a, flags_b, strict=True))
    only_a = sum(bool(x) and not y for x, y in pairs)
    only_b = sum(bool(y) and not x for x, y in pairs)
    both = sum(bool(x) and bool(y) for x, y in pairs)
    p = float(binomtest(only_a, only_a + only_b, 0.5).pvalue) if only_a + only_b else 1.0
    return only_a, only_b, both, p


def paired_rows(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (planner pair, lanes, density): paired collision counts, exact McNemar p, speed difference."""
    from .summary import mean_interval

    rows = []
    for name_a, name_b in _pairing(a, b):
        index_a = {(int(r["lanes"]), float(r["density"]), r["seed"]): r for r in a if r["planner"] == name_a}
        index_b = {(int(r["lanes"]), float(r["density"]), r["seed"]): r for r in b if r["planner"] == name_b}
        cells = sorted({k[:2] for k in index_a} | {k[:2] for k in index_b})
        for lanes, density in cells:
            keys = sorted((k for k in index_a if k[:2] == (lanes, density) and k in index_b), key=lambda k: k[2])
            only_a, only_b, both, p = discordant([index_a[k]["collided"] for k in keys],
                                                 [index_b[k]["collided"] for k in keys])
            diffs = [float(index_a[k]["mean_speed"]) - float(index_b[k]["mean_speed"]) for k in keys
                     if not index_a[k]["collided"] and not index_b[k]["collided"]]
            mean, low, high = mean_interval(diffs)
            rows.append({
                "a": name_a, "b": name_b, "lanes": lanes, "density": density, "paired_episodes": len(keys),
                "unpaired_a": sum(1 for k in index_a if k[:2] == (lanes, density)) - len(keys),
                "unpaired_b": sum(1 for k in index_b if k[:2] == (lanes, density)) - len(keys),
                "collided_a": only_a + both, "collided_b": only_b + both, "only_a": only_a, "only_b": only_b,
                "both": both, "mcnemar_exact_p": p,
                "speed_diff_mean": mean, "speed_diff_ci": [low, high], "speed_pairs": len(diffs),
            })
    return rows


def format_paired(rows: list[dict[str, Any]]) -> str:
    head = (f"{'A':14s} {'B':14s} {'lanes':>5s} {'density':>7s} {'pairs':>5s} {'A coll':>6s} {'B coll':>6s} "
            f"{'only A':>6s} {'only B':>6s} {'McNemar p':>9s}  speed A - B m/s [95% CI] (n)")
    lines = [head]
    for r in rows:
        if r["speed_diff_mean"] is None:
            speed = "- (0)"
        elif r["speed_diff_ci"][0] is None:
            speed = f"{r['speed_diff_mean']:+.2f} ({r['speed_pairs']})"
        else:
            speed = (f"{r['speed_diff_mean']:+.2f} [{r['speed_diff_ci'][0]:+.2f}, {r['speed_diff_ci'][1]:+.2f}] "
                     f"({r['speed_pairs']})")
        lines.append(f"{r['a']:14s} {r['b']:14s} {r['lanes']:5d} {r['density']:7.2f} {r['paired_episodes']:5d} "
                     f"{r['collided_a']:6d} {r['collided_b']:6d} {r['only_a']:6d} {r['only_b']:6d} "
                     f"{r['mcnemar_exact_p']:9.3g}  {speed}")
    return "\n".join(lines)


def compare_runs(a: str | Path, b: str | Path, out: str | Path | None = None) -> tuple[list[Path], str]:
    """Paired comparison of two bench runs on the same seeds: ``compare.json`` and
    ``compare.txt`` in ``out`` (default: run A's directory); returns (paths, table text)."""
    src_a, src_b = _records_path(a), _records_path(b)
    ra, _, _ = _prepare(load_records(src_a))
    rb, _, _ = _prepare(load_records(src_b))
    if not ra or not rb:
        raise ValueError(f"{src_a if not ra else src_b} holds no episode records")
    rows = paired_rows(ra, rb)
    if not any(r["paired_episodes"] for r in rows):
        raise ValueError("the two runs share no (lanes, density, seed): nothing to pair")
    out = Path(out) if out is not None else src_a.parent
    out.mkdir(parents=True, exist_ok=True)
    text = format_paired(rows)
    paths = [out / "compare.json", out / "compare.txt"]
    atomic_write_json(paths[0], {
        "a": str(src_a), "b": str(src_b),
        "pairs": "episodes with the same lanes, density and seed in both runs",
        "mcnemar_exact_p": "two-sided binomial test of only_a successes in only_a + only_b trials at 1/2",
        "speed_diff": "A - B per episode where both were collision-free; mean with 95 % t-interval",
        "rows": rows,
    })
    from ..io import atomic_write_text

    atomic_write_text(paths[1], f"A = {src_a}\nB = {src_b}\n" + text + "\n")
    return paths, text
