"""Convergence figures of the JAX projection, against Ipopt and the Clarabel SOCP.

    python docs/make_convergence.py                 # full run (a few minutes on 2 cores)
    python docs/make_convergence.py --quick         # smoke run: 3 scenes, few iterations
    python docs/make_convergence.py --no-cache      # re-solve Ipopt / SOCP even if cached

Runs the experiments of ``docs/convergence_experiments.py`` (which alone writes only the
numbers) and writes to --out (default docs/figures):
  convergence_residual.png      a. constraint violation per type vs iteration (float64)
  convergence_ipopt.png         b. distance to Ipopt's cold-start solution, objective ratio
  convergence_dtype.png         c. float32 vs float64
  convergence_rho.png           d. penalty rho sweep at fixed iteration budgets
  convergence_gradient.png      e. jax.grad vs central differences vs iteration count
  convergence_numbers.json      every number quoted in docs/convergence.md, plus the
                                reference solutions (reused by a later run when the
                                anchors xi* and the config match: Ipopt is the slow part)
"""

from __future__ import annotations

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import convergence_experiments  # noqa: E402  (docs/, this script's folder)
from convergence_experiments import BASE, OBJECTIVE_FLOOR, RATIO_LIMIT, SPREAD_LIMIT, TYPES, VIOLATION_TARGET  # noqa: E402
from diffproj.tolerances import tolerances_for  # noqa: E402

GROWTH = BASE.admm.rho_growth  # (start, end) factor on the penalties over a run

GRADIENT_TOLERANCE = tolerances_for("float64").gradient
PLOT_FLOOR = 1e-12  # exact zeros (constraint satisfied) are drawn here on log axes
RATIO_PLOT_FLOOR = 1e-6  # objective ratios are drawn from here on the log axis


def pct(values, qs=(10, 50, 90), axis=0):
    """Percentiles qs of values along axis, ignoring NaN."""
    v = np.asarray(values, np.float64)
    return [np.nanpercentile(v, q, axis=axis) for q in qs]


# ------------------------------------------------------------------------------ figures
def band(ax, x, values, label, color, floor=PLOT_FLOOR, ls="-", p90_line=True):
    """Median (line), 10-90 % band and a thin p90 line of values (n, len(x))."""
    lo, med, hi = pct(np.maximum(values, floor), axis=0)
    ax.fill_between(x, lo, hi, color=color, alpha=0.15, lw=0, label=f"{label} 10-90 %")
    ax.plot(x, med, color=color, lw=1.8, ls=ls, label=f"{label} median")
    if p90_line:
        ax.plot(x, hi, color=color, lw=0.8, ls=":", label=f"{label} p90")


def _iter_axis(ax, n_max, log_x=True):
    if log_x:
        ax.set_xscale("symlog", linthresh=1, linscale=0.3)
    ax.set_xlim(0, n_max)
    ax.set_xlabel("ADMM iteration k")
    ax.grid(True, which="major", alpha=0.3)


def fig_residual(out, iters, h64, tot64, n_problems, n_scenes):
    units = {"obstacle": "m", "velocity": "m/s",
             "acceleration": "m/s$^2$", "lane": "m"}
    N = int(iters[-1])
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    panels = [(t, h64[t], f"violation norm [{units[t]}]", f"{t} constraint") for t in TYPES]
    panels.append(("total", tot64, "$c_{res}$ = sum of the four norms [mixed units]", "total violation"))
    for ax, (name, values, ylabel, title), c in zip(axes.ravel(), panels, ("C0", "C1", "C2", "C3", "C4")):
        band(ax, iters, values, name, c)
        ax.axhline(VIOLATION_TARGET, color="k", ls="--", lw=0.8, label=f"target {VIOLATION_TARGET:g}")
        ax.set_yscale("log")
        ax.set_ylim(PLOT_FLOOR / 3, None)
        ax.set_title(title)
        ax.set_ylabel(ylabel)
        _iter_axis(ax, N)
        ax.legend(fontsize=7, loc="best", framealpha=0.7)
    ax = axes[1, 2]
    for name, c in zip(TYPES + ("total",), ("C0", "C1", "C2", "C3", "C4")):
        values = tot64 if name == "total" else h64[name]
        ax.plot(iters, 100 * np.mean(values > VIOLATION_TARGET, axis=0), color=c, lw=1.5, label=name)
    ax.set_ylabel(f"samples with violation > {VIOLATION_TARGET:g}  [%]")
    ax.set_title("fraction not yet within the target")
    ax.set_ylim(0, 100)
    _iter_axis(ax, N)
    ax.legend(fontsize=8)
    fig.suptitle(f"a. Constraint violation $\\|F\\xi_k - \\Pi_C(F\\xi_k)\\|$ of iterate k, float64, "
                 f"default $\\rho$ = 100 x growth {GROWTH[0]:g} -> {GROWTH[1]:g} over the {N} iterations ({n_problems} problems: {n_scenes} suite scenes x "
                 f"{n_problems // n_scenes} inputs); exact zeros drawn at {PLOT_FLOOR:g}", fontsize=11)
    fig.tight_layout()
    fig.savefig(out / "convergence_residual.png", dpi=110)
    plt.close(fig)


def fig_ipopt(out, cps, dist, ratio, n_ok, n_total):
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    x = np.asarray(cps, float)
    ax = axes[0]
    band(ax, x, dist, "distance", "C0")
    ax.set_yscale("log")
    _iter_axis(ax, cps[-1])
    ax.set_ylabel("$\\max_i|\\xi_{k,i} - \\xi_{Ipopt,i}|\\, /\\, \\max(1, \\max_i|\\xi_{Ipopt,i}|)$  [-]")
    ax.set_title("relative max-norm distance to Ipopt's cold-start solution")
    ax.legend(fontsize=8)
    ax = axes[1]
    band(ax, x[1:], ratio[:, 1:], "ratio", "C1", floor=RATIO_PLOT_FLOOR)
    ax.axhline(1.0, color="k", lw=0.8, label="equal objective")
    ax.axhline(RATIO_LIMIT, color="k", ls="--", lw=0.8, label=f"{RATIO_LIMIT:g} (reference.compare tolerance)")
    ax.set_yscale("log")
    _iter_axis(ax, cps[-1])
    ax.set_xlim(1, cps[-1])
    ax.set_ylabel("$J(\\xi_k)\\, /\\, J(\\xi_{Ipopt})$,   $J = \\frac{1}{2}\\|\\xi - \\xi^*\\|^2$  [-]")
    ax.set_title("JAX objective / Ipopt objective (from k = 1; J($\\xi_0$) = 0)")
    ax.legend(fontsize=8)
    fig.suptitle(f"b. JAX iterates vs Ipopt (float64): {n_ok} of {n_total} problems, those where Ipopt "
                 f"succeeded and J(Ipopt) > {OBJECTIVE_FLOOR:g} m$^2$", fontsize=11)
    fig.tight_layout()
    fig.savefig(out / "convergence_ipopt.png", dpi=110)
    plt.close(fig)


def fig_dtype(out, iters, tot64, tot32, cps, d3264, n_problems):
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    ax = axes[0]
    band(ax, iters, tot64, "float64", "C0", p90_line=False)
    band(ax, iters, tot32, "float32", "C3", ls="--", p90_line=False)
    ax.axhline(VIOLATION_TARGET, color="k", ls=":", lw=0.8, label=f"target {VIOLATION_TARGET:g}")
    ax.set_yscale("log")
    ax.set_ylim(PLOT_FLOOR / 3, None)
    _iter_axis(ax, int(iters[-1]))
    ax.set_ylabel("$c_{res}$ = sum of the four violation norms [mixed units]")
    ax.set_title(f"total constraint violation (exact zeros drawn at {PLOT_FLOOR:g})")
    ax.legend(fontsize=8)
    ax = axes[1]
    band(ax, np.asarray(cps, float), d3264, "distance", "C2")
    ax.plot(cps, np.max(d3264, axis=0), color="k", lw=0.8, label="distance max")
    ax.set_yscale("log")
    _iter_axis(ax, cps[-1])
    ax.set_ylabel("$\\max_i|\\xi^{32}_{k,i} - \\xi^{64}_{k,i}|\\, /\\, \\max(1, \\max_i|\\xi^{64}_{k,i}|)$  [-]")
    ax.set_title("relative distance between the float32 and float64 iterates")
    ax.legend(fontsize=8)
    fig.suptitle(f"c. float32 vs float64 from the same anchors xi* ({n_problems} problems)", fontsize=11)
    fig.tight_layout()
    fig.savefig(out / "convergence_dtype.png", dpi=110)
    plt.close(fig)


def fig_rho(out, rho_res):
    budgets = sorted({int(b) for r in rho_res.values() for b in r})
    rhos = sorted(rho_res, key=float)
    x = np.asarray([float(r) for r in rhos])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    for bi, b in enumerate(budgets):
        c = f"C{bi}"
        res = [rho_res[r][str(b)]["violation"] for r in rhos]
        gap = [rho_res[r][str(b)]["objective_gap"] for r in rhos]
        conv = [rho_res[r][str(b)]["fraction_converged"] for r in rhos]
        axes[0].plot(x, [max(s["median"], PLOT_FLOOR) for s in res], "o-", color=c, label=f"{b} it. median")
        axes[0].plot(x, [max(s["p90"], PLOT_FLOOR) for s in res], "s--", color=c, label=f"{b} it. p90")
        axes[1].plot(x, [s["median"] for s in gap], "o-", color=c, label=f"{b} it. median")
        axes[1].plot(x, [s["p90"] for s in gap], "s--", color=c, label=f"{b} it. p90")
        axes[2].plot(x, [100 * f for f in conv], "o-", color=c, label=f"{b} iterations")
    axes[0].axhline(VIOLATION_TARGET, color="k", ls=":", lw=0.8, label=f"target {VIOLATION_TARGET:g}")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("final total violation $c_{res}$ [mixed: m, m/s, m/s$^2$]")
    axes[0].set_title("constraint violation at the budget")
    axes[1].set_yscale("symlog", linthresh=1e-3)
    axes[1].axhline(0.0, color="k", lw=0.8)
    axes[1].set_ylabel("$(J_{JAX} - J_{ref}) / J_{ref}$  [-]  (symlog)")
    axes[1].set_title("objective gap (ref: SOCP if obstacle-free, else Ipopt)")
    axes[2].set_ylabel(f"samples with $c_{{res}} \\leq$ {VIOLATION_TARGET:g}  [%]")
    axes[2].set_title("converged fraction")
    axes[2].set_ylim(0, 105)
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel(f"base penalty $\\rho$ (all four equal; growth {GROWTH[0]:g} -> {GROWTH[1]:g} over the budget)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("d. Effect of the penalty $\\rho$ at fixed iteration budgets, float64", fontsize=11)
    fig.tight_layout()
    fig.savefig(out / "convergence_rho.png", dpi=110)
    plt.close(fig)


def fig_gradient(out, grad_rows):
    fig, axes = plt.subplots(1, 2, figsize=(13, 5), sharey=True)
    for ax, loss in zip(axes, ("residual_sum", "reconstruction")):
        rows = [r for r in grad_rows if r["loss"] == loss]
        scenes = sorted({r["scene"] for r in rows})
        for si, s in enumerate(scenes):
            rr = sorted((r for r in rows if r["scene"] == s), key=lambda r: r["iterations"])
            it = [r["iterations"] for r in rr]
            err = [max(r["max_rel_error"], 1e-16) for r in rr]
            ax.plot(it, err, "o-", color=f"C{si}", label=s)
            bad = [(i, e) for i, e, r in zip(it, err, rr) if not r["resolved"]]
            if bad:
                ax.plot(*zip(*bad), "x", color="k", ms=11, mew=2)
        ax.plot([], [], "x", color="k", ms=11, mew=2,
                label=f"FD not resolved (h vs h/2 spread > {SPREAD_LIMIT:g})")
        ax.axhline(GRADIENT_TOLERANCE, color="k", ls="--", lw=0.8,
                   label=f"float64 gradient tolerance {GRADIENT_TOLERANCE:g}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("unrolled projection iterations N")
        ax.set_title(f"{loss.replace('_', ' ')} loss")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("$\\max_i |g_i - d_i|\\, /\\, \\max(\\|g\\|_\\infty, \\|d\\|_\\infty)$  [-]")
    fig.suptitle("e. jax.grad (g) vs Richardson central differences (d) w.r.t. z = [p (8), "
                 "$\\lambda_0$ (22)], float64", fontsize=11)
    fig.tight_layout()
    fig.savefig(out / "convergence_gradient.png", dpi=110)
    plt.close(fig)


def draw(out, curves) -> None:
    """The five figures from the curves of ``convergence_experiments.run``."""
    c = curves
    fig_residual(out, c["iters"], c["h64"], c["tot64"], c["problems"], c["scenes"])
    fig_ipopt(out, c["checkpoints"], c["ipopt_distance"], c["ipopt_ratio"], c["ipopt_used"], c["problems"])
    fig_dtype(out, c["iters"], c["tot64"], c["tot32"], c["checkpoints"], c["distance_32_64"], c["problems"])
    fig_rho(out, c["rho"])
    fig_gradient(out, c["gradient_rows"])


def main(argv=None) -> int:
    return convergence_experiments.main(argv, description=__doc__.splitlines()[0], draw=draw)


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
