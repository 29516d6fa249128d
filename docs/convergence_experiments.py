"""The convergence experiments of docs/convergence.md: numbers only (JSON, no figures).

    python docs/convergence_experiments.py            # full run: 16 scenes x 8 inputs, 2000 iterations
    python docs/convergence_experiments.py --quick    # smoke run: 3 scenes, few iterations
    python docs/convergence_experiments.py --no-cache # re-solve Ipopt / SOCP even if cached

Writes ``convergence_numbers.json`` to --out (default docs/figures): every number quoted in
docs/convergence.md, plus the reference solutions (reused by a later run when the anchors
xi* and the config match: Ipopt is the slow part). ``docs/make_convergence.py`` runs the
same experiments (``run``) and draws the five figures from their curves:

  a. constraint violation per type vs iteration (float64)
  b. distance to Ipopt's cold-start solution, objective ratio
  c. float32 vs float64
  d. penalty rho sweep at fixed iteration budgets
  e. jax.grad vs central differences vs iteration count

Everything is deterministic: the scenes and behavioural inputs come from the built-in
suite (fixed seed 2023), and nothing else is random.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from diffproj.basis import make_basis  # noqa: E402
from diffproj.config import ProjectionConfig  # noqa: E402
from diffproj.io import atomic_write_json  # noqa: E402
from diffproj.projection import ProjectionSolver  # noqa: E402
from diffproj.qp import BehaviouralQP  # noqa: E402
from diffproj.scene import Scene  # noqa: E402
from diffproj.tolerances import tolerances_for  # noqa: E402
from reference.ipopt import solve_projection_ipopt  # noqa: E402
from reference.socp import solve_projection_socp  # noqa: E402
from reference.suite import builtin_suite  # noqa: E402
from verify.common import relative_max_distance  # noqa: E402
from verify.gradcheck import check_gradient, compare_gradients  # noqa: E402
from verify.gradcheck import reconstruction_loss, residual_sum_loss  # noqa: E402
from verify import tolerances_reference as TOL  # noqa: E402

# Subset of the built-in suite: every traffic category, every adversarial corner, and
# obstacle-free scenes at low and high speed (16 scenes x 8 inputs = 128 problems).
FULL_SCENES = [
    "2-lane-sparse-00", "2-lane-medium-00", "2-lane-dense-00", "2-lane-dense-01",
    "4-lane-sparse-00", "4-lane-medium-00", "4-lane-dense-00", "4-lane-dense-01",
    "adversarial-standing-start", "adversarial-just-outside-ellipse",
    "adversarial-duplicate-obstacles", "adversarial-fast-from-behind", "adversarial-cut-in",
    "adversarial-boxed-in", "obstacle-free-00", "obstacle-free-03",
]
QUICK_SCENES = ["2-lane-medium-00", "adversarial-cut-in", "obstacle-free-00"]
# iterates are kept at every iteration up to 100, then every 10th (two compiled segment lengths)
FULL_CHECKPOINTS = list(range(0, 100)) + list(range(100, 2001, 10))
QUICK_CHECKPOINTS = list(range(0, 20)) + list(range(20, 201, 10))
RHOS = [10.0, 30.0, 100.0, 300.0, 1000.0]
RHO_BUDGETS_FULL = [100, 1000]
RHO_BUDGETS_QUICK = [50, 200]
GRAD_ITERATIONS_FULL = [1, 5, 10, 20, 50, 100]
GRAD_ITERATIONS_QUICK = [1, 5, 10]
GRAD_SCENES_FULL = ["2-lane-medium-00", "4-lane-dense-00", "adversarial-cut-in"]
GRAD_SCENES_QUICK = ["2-lane-medium-00"]
# central-difference steps for z = [p (8,), lam0 (22,)]: p as in tests/test_gradients.py, lam0
# the step figure e was made with (verify.tolerances_reference)
GRAD_EPS = np.concatenate([np.full(8, TOL.FD_STEP_INPUTS), np.full(22, TOL.FD_STEP_MULTIPLIERS_FIGURE)])
# finite differences whose steps h and h/2 disagree by more than this (relative to the
# gradient) do not resolve a derivative (same limit as tests/test_gradients.py)
SPREAD_LIMIT = TOL.FD_SPREAD_LIMIT
VIOLATION_TARGET = tolerances_for("float64").projection_residual
FLOAT32_RESIDUAL = tolerances_for("float32").projection_residual
RATIO_LIMIT = TOL.IPOPT_OBJECTIVE_RATIO  # JAX / Ipopt objective accepted by reference.compare
# relative objective gap to the reference accepted in the rho sweep: the same criterion
GAP_LIMIT = RATIO_LIMIT - 1.0
# reference objectives (m^2) at or below this are ~0 (xi* nearly feasible): no ratio or gap
OBJECTIVE_FLOOR = TOL.OBJECTIVE_FLOOR
TYPES = ("obstacle", "velocity", "acceleration", "lane")
BASE = ProjectionConfig()


# ------------------------------------------------------------------------------ helpers
rel_dist = relative_max_distance


def first_stay_below(curve, threshold):
    """First index k with curve[j] <= threshold for all j >= k (None if never)."""
    bad = np.nonzero(np.asarray(curve) > threshold)[0]
    if bad.size == 0:
        return 0
    k = int(bad[-1]) + 1
    return k if k < len(curve) else None


def stack_scenes(specs) -> Scene:
    return Scene(*(np.stack([np.asarray(getattr(s.scene, f), np.float64) for s in specs])
                   for f in Scene._fields))


def fl(x):
    """JSON-safe float (None for nan/inf)."""
    x = float(x)
    return x if np.isfinite(x) else None


def summary(values):
    v = np.asarray([x for x in np.ravel(values) if x is not None and np.isfinite(x)], np.float64)
    if v.size == 0:
        return {"count": 0}
    return {"count": int(v.size), "p10": float(np.percentile(v, 10)), "median": float(np.median(v)),
            "p90": float(np.percentile(v, 90)), "max": float(np.max(v))}


# ------------------------------------------------------------------------------ JAX runs
class Chain:
    """Runs the projection for all scenes x samples at once, in segments between
    checkpoints, continuing each segment exactly from the previous one's (xi, dual)."""

    def __init__(self, config: ProjectionConfig):
        self.solver = ProjectionSolver(config)
        self._fns = {}

    def _fn(self, length: int):
        if length not in self._fns:
            solver = self.solver

            def one(x, s, st):
                return solver.run(x, s, iterations=length, state=st)

            per_scene = jax.vmap(one, in_axes=(0, None, 0))
            self._fns[length] = jax.jit(jax.vmap(per_scene, in_axes=(0, 0, 0)))
        return self._fns[length]

    def run(self, xi_star, scenes: Scene, checkpoints, dtype):
        """xi_star (S, B, 2n). Returns (xis at checkpoints (C, S, B, 2n) float64,
        residual history dict type -> (S, B, checkpoints[-1] + 1) float64)."""
        x_star = jnp.asarray(xi_star, dtype)
        sc = scenes._replace(**{f: jnp.asarray(getattr(scenes, f), dtype) for f in Scene._fields})
        solver = self.solver
        init = jax.vmap(jax.vmap(lambda x, s: solver.init(x, s, ramp=checkpoints[-1]), in_axes=(0, None)))
        st = init(x_star, sc)
        xis = [np.asarray(x_star, np.float64)]
        hist = {t: [] for t in TYPES}
        for k0, k1 in zip(checkpoints[:-1], checkpoints[1:]):
            state = self._fn(k1 - k0)(x_star, sc, st)
            st = state.state
            xis.append(np.asarray(state.xi, np.float64))
            for t in TYPES:
                h = np.asarray(getattr(state.history, t), np.float64)
                hist[t].append(h if not hist[t] else h[..., 1:])
        if checkpoints[0] != 0:
            raise ValueError("checkpoints must start at 0")
        return np.stack(xis), {t: np.concatenate(hist[t], axis=-1) for t in TYPES}


def objective(xi, xi_star):
    return 0.5 * np.sum((np.asarray(xi, np.float64) - np.asarray(xi_star, np.float64)) ** 2, axis=-1)


# ------------------------------------------------------------------------------ references
def reference_solutions(specs, xi_star, cache, use_cache: bool, max_wall_time_s: float):
    """Ipopt cold start (all scenes) and the SOCP optimum (obstacle-free scenes) per sample."""
    out = {}
    reused = solved = 0
    t0 = time.perf_counter()
    for i, spec in enumerate(specs):
        recs = []
        old = cache.get(spec.name, []) if use_cache else []
        for j in range(xi_star.shape[1]):
            xs = xi_star[i, j]
            prev = old[j] if j < len(old) else None
            if (prev is not None and prev.get("max_wall_time_s") == max_wall_time_s
                    and np.max(np.abs(np.asarray(prev["xi_star"]) - xs)) <= 1e-12):
                recs.append(prev)
                reused += 1
                continue
            ip = solve_projection_ipopt(xs, spec.scene, BASE, max_wall_time_s=max_wall_time_s)
            rec = {"xi_star": xs.tolist(), "ipopt_xi": ip.xi.tolist(), "ipopt_objective": fl(ip.objective),
                   "ipopt_success": bool(ip.success), "ipopt_status": ip.status,
                   "ipopt_time_s": float(ip.wall_time_s), "ipopt_violation": fl(ip.max_violation),
                   "ipopt_iterations": int(ip.iterations), "max_wall_time_s": max_wall_time_s}
            if float(np.sum(spec.scene.mask)) == 0:
                so = solve_projection_socp(xs, spec.scene, BASE)
                rec.update({"socp_success": bool(so.success), "socp_status": so.status,
                            "socp_objective": fl(so.objective),
                            "socp_xi": None if so.xi is None else so.xi.tolist()})
            recs.append(rec)
            solved += 1
        out[spec.name] = recs
    print(f"references: {solved} solved, {reused} reused from cache "
          f"({time.perf_counter() - t0:.1f} s)", flush=True)
    return out


# ------------------------------------------------------------------------------ main
def headline(nb):
    """Print the numbers docs/convergence.md quotes."""
    a, b, c, d = nb["a_residual"], nb["b_ipopt"], nb["c_dtype"], nb["d_rho"]
    print(f"a. median c_res stays <= {VIOLATION_TARGET:g} from iteration "
          f"{a['median_total_first_stays_below_target']}; p90 from {a['p90_total_first_stays_below_target']}; "
          f"by category {a['median_total_first_stays_below_target_by_category']}")
    for k, v in a["at"].items():
        print(f"   k={k:>5}: median c_res {v['total']['median']:.2e}, p90 {v['total']['p90']:.2e}, "
              f"fraction <= target {v['fraction_total_le_target']:.3f}")
    print(f"b. Ipopt succeeded on {b['ipopt_success']} of {nb['problems']}; used {b['samples_used']}")
    for k, v in b["at"].items():
        print(f"   k={k:>5}: distance median {v['distance']['median']:.2e} p90 {v['distance']['p90']:.2e}; "
              f"J/J_ipopt median {v['objective_ratio']['median']:.4f} p90 {v['objective_ratio']['p90']:.3f}; "
              f"converged and ratio <= {RATIO_LIMIT:g}: {v['fraction_converged_and_ratio_le_1.05']:.3f}")
    for k, v in c["at"].items():
        dd = v["distance_32_64"]
        print(f"c. k={k:>5}: |xi32 - xi64| median {dd['median']:.2e} p90 {dd['p90']:.2e} max {dd['max']:.2e}; "
              f"float32 median c_res {v['float32_total']['median']:.2e}")
    for r, per in d["results"].items():
        for bb, v in per.items():
            print(f"d. rho={float(r):6g} N={bb:>5}: median c_res {v['violation']['median']:.2e}, "
                  f"converged {v['fraction_converged']:.3f}, median gap {v['objective_gap']['median']:.3e}, "
                  f"converged and gap <= 5 %: {v['fraction_converged_and_gap_le_0.05']:.3f}")
    print(f"d. best rho {d['best_rho_by_fraction_converged_and_gap_le_5pct']}")
    for row in nb["e_gradient"]["rows"]:
        print(f"e. {row['scene']:20s} {row['loss']:15s} N={row['iterations']:4d} "
              f"err {row['max_rel_error']:.2e} spread {float('nan') if row['relative_spread'] is None else row['relative_spread']:.1e}")


def build_parser(description: str) -> argparse.ArgumentParser:
    """The options of this script and of docs/make_convergence.py."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", default=None,
                    help="output folder (default docs/figures, or docs/figures/quick with --quick)")
    ap.add_argument("--quick", action="store_true", help="small smoke version")
    ap.add_argument("--no-cache", action="store_true", help="ignore cached reference solutions")
    ap.add_argument("--max-wall-time", type=float, default=5.0,
                    help="Ipopt time limit per solve (s; default 5, reference.compare uses 10)")
    return ap


def output_folder(args: argparse.Namespace) -> Path:
    out = Path(args.out) if args.out else ROOT / "docs" / "figures" / ("quick" if args.quick else "")
    out.mkdir(parents=True, exist_ok=True)
    return out


class Results(NamedTuple):
    """numbers: what convergence_numbers.json holds (every number docs/convergence.md
    quotes, and the reference solutions); curves: the arrays the figures draw."""

    numbers: dict
    curves: dict


def run(args: argparse.Namespace, numbers_path: Path) -> Results:
    """All five experiments; reference solutions cached in ``numbers_path`` are reused
    (unless ``args.no_cache``) when their anchors and Ipopt time limit match."""
    t_start = time.perf_counter()

    names = QUICK_SCENES if args.quick else FULL_SCENES
    samples = 4 if args.quick else 8
    cps = QUICK_CHECKPOINTS if args.quick else FULL_CHECKPOINTS
    budgets = RHO_BUDGETS_QUICK if args.quick else RHO_BUDGETS_FULL
    grad_iters = GRAD_ITERATIONS_QUICK if args.quick else GRAD_ITERATIONS_FULL
    grad_scenes = GRAD_SCENES_QUICK if args.quick else GRAD_SCENES_FULL
    suite = {s.name: s for s in builtin_suite()}
    specs = [suite[n] for n in names]
    scenes = stack_scenes(specs)
    p = np.stack([s.behaviour[:samples] for s in specs])  # (S, B, 8)
    qp = BehaviouralQP()
    xi_star = np.asarray(jax.vmap(lambda pp, e: qp.solve(pp, e))(jnp.asarray(p), jnp.asarray(scenes.ego)))
    S, B, _ = xi_star.shape
    obstacle_free = np.array([float(np.sum(s.scene.mask)) == 0 for s in specs])

    cache = {}
    if numbers_path.exists() and not args.no_cache:
        try:
            cache = json.loads(numbers_path.read_text()).get("references", {})
        except (ValueError, OSError):
            cache = {}
    refs = reference_solutions(specs, xi_star, cache, not args.no_cache, args.max_wall_time)
    ip_xi = np.array([[r["ipopt_xi"] for r in refs[n]] for n in names])
    ip_obj = np.array([[r["ipopt_objective"] if r["ipopt_objective"] is not None else np.nan
                        for r in refs[n]] for n in names])
    ip_ok = np.array([[r["ipopt_success"] for r in refs[n]] for n in names])
    ref_obj = ip_obj.copy()  # SOCP optimum where obstacle-free, else Ipopt
    ref_ok = ip_ok.copy()
    for i, n in enumerate(names):
        if obstacle_free[i]:
            for j, r in enumerate(refs[n]):
                ref_ok[i, j] = r["socp_success"]
                ref_obj[i, j] = r["socp_objective"] if r["socp_objective"] is not None else np.nan

    # ---- float64 and float32 chains at the default penalties
    t0 = time.perf_counter()
    chain = Chain(BASE)
    xis64, hist64 = chain.run(xi_star, scenes, cps, jnp.float64)
    t64 = time.perf_counter() - t0
    t0 = time.perf_counter()
    xis32, hist32 = chain.run(xi_star, scenes, cps, jnp.float32)
    t32 = time.perf_counter() - t0
    print(f"float64 chain {t64:.1f} s, float32 chain {t32:.1f} s", flush=True)
    N = cps[-1]
    iters = np.arange(N + 1)
    flat = lambda a: a.reshape((S * B,) + a.shape[2:])  # noqa: E731
    h64 = {t: flat(hist64[t]) for t in TYPES}
    h32 = {t: flat(hist32[t]) for t in TYPES}
    tot64 = sum(h64[t] for t in TYPES)
    tot32 = sum(h32[t] for t in TYPES)
    numbers: dict = {"scenes": names, "samples_per_scene": B, "problems": S * B,
                     "quick": bool(args.quick), "iterations": N, "checkpoints": cps,
                     "config": BASE.to_dict(), "timing_s": {"float64_chain": t64, "float32_chain": t32}}

    curves: dict = {"iters": iters, "h64": h64, "tot64": tot64, "tot32": tot32, "checkpoints": cps,
                    "problems": S * B, "scenes": S}

    # ---- a. residuals
    med_tot = np.median(tot64, axis=0)
    p90_tot = np.percentile(tot64, 90, axis=0)
    a = {"violation_target": VIOLATION_TARGET,
         "median_total_first_stays_below_target": first_stay_below(med_tot, VIOLATION_TARGET),
         "p90_total_first_stays_below_target": first_stay_below(p90_tot, VIOLATION_TARGET),
         "per_type_median_first_stays_below_target": {
             t: first_stay_below(np.median(h64[t], axis=0), VIOLATION_TARGET) for t in TYPES},
         "at": {}}
    for k in sorted({c for c in (10, 100, 1000, N) if c <= N}):
        a["at"][str(k)] = {"total": summary(tot64[:, k]),
                           "fraction_total_le_target": float(np.mean(tot64[:, k] <= VIOLATION_TARGET)),
                           **{t: summary(h64[t][:, k]) for t in TYPES}}
    category = np.repeat([("obstacle-free" if n.startswith("obstacle-free") else
                          "adversarial" if n.startswith("adversarial") else "traffic") for n in names], B)
    a["median_total_first_stays_below_target_by_category"] = {
        cat: first_stay_below(np.median(tot64[category == cat], axis=0), VIOLATION_TARGET)
        for cat in ("traffic", "adversarial", "obstacle-free") if np.any(category == cat)}
    a["fraction_total_le_target_at_end_by_category"] = {
        cat: float(np.mean(tot64[category == cat, -1] <= VIOLATION_TARGET))
        for cat in ("traffic", "adversarial", "obstacle-free") if np.any(category == cat)}
    a["not_converged_at_end_by_scene"] = {
        n: int(np.sum(hist64_tot > VIOLATION_TARGET)) for n, hist64_tot in
        zip(names, sum(hist64[t][..., -1] for t in TYPES))}
    numbers["a_residual"] = a

    # ---- b. distance and objective vs Ipopt
    X64 = xis64.reshape((len(cps), S * B, -1))
    use = (flat(ip_ok) & (flat(ip_obj) > OBJECTIVE_FLOOR)).astype(bool)
    dist = rel_dist(X64[:, use], flat(ip_xi)[use][None])  # (C, n)
    obj64 = objective(X64, flat(xi_star)[None])  # (C, S B)
    ratio = obj64[:, use] / flat(ip_obj)[use][None]
    curves |= {"ipopt_distance": dist.T, "ipopt_ratio": ratio.T, "ipopt_used": int(use.sum())}
    b = {"ipopt_success": int(flat(ip_ok).sum()),
         "ipopt_objective_le_1e-6": int(np.sum(flat(ip_ok) & (flat(ip_obj) <= OBJECTIVE_FLOOR))),
         "samples_used": int(use.sum()),
         "ipopt_time_s": summary([r["ipopt_time_s"] for n in names for r in refs[n]]),
         "at": {}}
    for ci, k in enumerate(cps):
        if k in (10, 100, 1000, N):
            r = ratio[ci]
            ok_k = (tot64[:, k] <= VIOLATION_TARGET)[use]
            b["at"][str(k)] = {
                "distance": summary(dist[ci]), "objective_ratio": summary(r),
                "fraction_ratio_le_1.05": float(np.mean(r <= RATIO_LIMIT)),
                "fraction_converged_and_ratio_le_1.05": float(np.mean(ok_k & (r <= RATIO_LIMIT))),
                "fraction_ratio_lt_1": float(np.mean(r < 1.0 - 1e-9)),
                "fraction_converged_and_ratio_lt_1": float(np.mean(ok_k & (r < 1.0 - 1e-9)))}
    numbers["b_ipopt"] = b
    # obstacle-free: Ipopt vs SOCP (sanity of the Ipopt reference)
    of = []
    for i, n in enumerate(names):
        if obstacle_free[i]:
            for r in refs[n]:
                if r["socp_success"] and r["ipopt_success"] and r["socp_objective"] > 1e-9:
                    of.append((r["ipopt_objective"] - r["socp_objective"]) / r["socp_objective"])
    b["obstacle_free_ipopt_vs_socp_gap"] = summary(of)

    # ---- c. float32 vs float64
    X32 = xis32.reshape((len(cps), S * B, -1))
    d3264 = rel_dist(X32, X64)  # (C, S B)
    curves["distance_32_64"] = d3264.T
    c = {"at": {}}
    for ci, k in enumerate(cps):
        if k in (10, 100, 1000, N):
            c["at"][str(k)] = {"distance_32_64": summary(d3264[ci]),
                               "float32_total": summary(tot32[:, k]), "float64_total": summary(tot64[:, k]),
                               "float32_fraction_total_le_target": float(np.mean(tot32[:, k] <= VIOLATION_TARGET)),
                               "float32_fraction_total_le_1e-2": float(np.mean(tot32[:, k] <= FLOAT32_RESIDUAL))}
    c["float32_median_total_first_stays_below_target"] = first_stay_below(np.median(tot32, axis=0),
                                                                          VIOLATION_TARGET)
    c["float32_median_total_min"] = float(np.min(np.median(tot32, axis=0)))
    numbers["c_dtype"] = c

    # ---- d. rho sweep (all four penalties equal)
    rho_res = {}
    t0 = time.perf_counter()
    ref_use = flat(ref_ok) & (flat(ref_obj) > OBJECTIVE_FLOOR)
    for rho in RHOS:
        cfg = BASE.updated(rho_obstacle=rho, rho_velocity=rho, rho_acceleration=rho, rho_lane=rho)
        if rho == BASE.admm.rho_obstacle and all(bb in cps for bb in budgets):
            xs = np.stack([xis64[cps.index(bb)] for bb in budgets])
            tot = np.stack([sum(hist64[t][..., bb] for t in TYPES) for bb in budgets])
        else:
            xs_, h_ = Chain(cfg).run(xi_star, scenes, [0] + budgets, jnp.float64)
            xs = xs_[1:]
            tot = np.stack([sum(h_[t][..., bb] for t in TYPES) for bb in budgets])
        rho_res[str(rho)] = {}
        for bi, bb in enumerate(budgets):
            xb = xs[bi].reshape(S * B, -1)
            tb = tot[bi].reshape(S * B)
            gap = (objective(xb, flat(xi_star)) - flat(ref_obj)) / flat(ref_obj)
            rho_res[str(rho)][str(bb)] = {
                "violation": summary(tb), "fraction_converged": float(np.mean(tb <= VIOLATION_TARGET)),
                "objective_gap": summary(gap[ref_use]),
                "objective_gap_converged_only": summary(gap[ref_use & (tb <= VIOLATION_TARGET)]),
                "fraction_converged_and_gap_le_0.05": float(np.mean((tb <= VIOLATION_TARGET)[ref_use]
                                                                    & (gap[ref_use] <= GAP_LIMIT)))}
    t_rho = time.perf_counter() - t0
    curves["rho"] = rho_res
    best = {}
    for bb in budgets:
        score = {r: v[str(bb)]["fraction_converged_and_gap_le_0.05"] for r, v in rho_res.items()}
        best[str(bb)] = max(score, key=lambda r: (score[r], -rho_res[r][str(bb)]["violation"]["median"]))
    numbers["d_rho"] = {"rhos": RHOS, "budgets": budgets, "samples_with_reference": int(ref_use.sum()),
                        "results": rho_res,
                        "best_rho_by_fraction_converged_and_gap_le_5pct": best, "time_s": t_rho}
    print(f"rho sweep {t_rho:.1f} s", flush=True)

    # ---- e. gradient error vs iteration count
    t0 = time.perf_counter()
    grad_rows = []
    t_basis = make_basis().t

    def rec_z(z, scene, expert, solver):
        return reconstruction_loss(z[:8], z[8:], scene, expert, solver)

    def res_z(z, scene, expert, solver):
        del expert
        return residual_sum_loss(z[:8], z[8:], scene, solver)

    for sname in grad_scenes:
        spec = suite[sname]
        scene = Scene(*(jnp.asarray(np.asarray(a, np.float64)) for a in spec.scene))
        pz = np.asarray(spec.behaviour[0], np.float64)
        z = np.concatenate([pz, np.zeros(22)])
        v0 = float(spec.scene.ego[0])
        # expert: constant speed max(v0, 5) m/s, drifting 1 m left over the horizon
        expert = jnp.asarray(np.concatenate([max(v0, 5.0) * t_basis, t_basis / t_basis[-1]]))
        for n_it in grad_iters:
            solver = ProjectionSolver(BASE.updated(iterations=n_it))
            for lname, f in (("residual_sum", res_z), ("reconstruction", rec_z)):
                try:  # Richardson differences report their own h vs h/2 spread
                    res = check_gradient(f, z, GRAD_EPS, args=(scene, expert, solver), richardson=True)
                except TypeError:  # verify.gradcheck without the richardson option
                    res = check_gradient(f, z, GRAD_EPS, args=(scene, expert, solver))
                p_err = compare_gradients(res.autodiff[:8], res.finite_difference[:8])[0]
                l_err = compare_gradients(res.autodiff[8:], res.finite_difference[8:])[0]
                spread = res.relative_spread() if hasattr(res, "relative_spread") else float("nan")
                grad_rows.append({"scene": sname, "loss": lname, "iterations": n_it,
                                  "max_rel_error": res.max_rel_error, "norm_rel_error": res.norm_rel_error,
                                  "p_block_error": p_err, "lam0_block_error": l_err,
                                  "finite": res.finite, "value": res.value,
                                  "grad_inf_norm": float(np.max(np.abs(res.autodiff))),
                                  "relative_spread": fl(spread), "resolved": bool(spread <= SPREAD_LIMIT)})
                print(f"  grad {sname:28s} {lname:15s} N={n_it:4d} err {res.max_rel_error:.2e} "
                      f"spread {spread:.1e}", flush=True)
    t_grad = time.perf_counter() - t0
    curves["gradient_rows"] = grad_rows
    numbers["e_gradient"] = {"eps_p": TOL.FD_STEP_INPUTS, "eps_lam0": TOL.FD_STEP_MULTIPLIERS_FIGURE, "relative_steps": True, "richardson": True,
                             "spread_limit": SPREAD_LIMIT, "lam0": "zeros",
                             "expert": "constant speed max(v0, 5) m/s, y drifting 0 -> 1 m",
                             "behaviour": "first input of each scene",
                             "rows": grad_rows, "time_s": t_grad}
    print(f"gradient checks {t_grad:.1f} s", flush=True)

    numbers["timing_s"]["total"] = time.perf_counter() - t_start
    numbers["references"] = refs
    return Results(numbers, curves)


def main(argv=None, *, description: str | None = None, draw=None) -> int:
    """Run the experiments, write convergence_numbers.json and print the headline numbers;
    ``draw(out, curves)``, when given, draws the figures first (docs/make_convergence.py)."""
    args = build_parser(description or __doc__.splitlines()[0]).parse_args(argv)
    out = output_folder(args)
    numbers_path = out / "convergence_numbers.json"
    numbers, curves = run(args, numbers_path)
    if draw is not None:
        draw(out, curves)
    atomic_write_json(numbers_path, numbers)
    headline(numbers)
    print(f"wrote {numbers_path}{' and 5 figures' if draw is not None else ''} in {out} "
          f"({numbers['timing_s']['total']:.0f} s)")
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
