"""Score the JAX projection on the built-in suite against *stored* references.

``python -m reference.compare --json docs/figures/compare_full.jsonl`` records, per suite
sample, the behavioural input and its reference objective: the independent reference
(reference/multistart.py: Ipopt from starts built from the problem alone, the best judged
feasible; the SOCP optimum for obstacle-free samples). A file written before that design
holds the lower of Ipopt's cold start at xi* and its warm start at the answer of the run
that wrote it (and the SOCP optimum): ``StoredSuite.independent`` says which. Re-solving
the references takes minutes to hours; the JAX side takes seconds to minutes. This module
re-runs only the JAX side, so that a solver variant (or a regression) can be judged on the
same 216 problems: by the default test suite, and by ``benchmarks/rho_growth.py``. Answers
are judged by verify/judge.py, never by the solver's own residual."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from verify import tolerances_reference as TOL

STORED = Path(__file__).resolve().parent.parent / "docs" / "figures" / "compare_full.jsonl"


class StoredSuite(NamedTuple):
    names: list  # (scene, sample index) per row
    behaviour: np.ndarray  # (S, 8)
    scene_index: np.ndarray  # (S,) index into ``specs``
    specs: list  # the suite's SceneSpecs, in file order
    reference: np.ndarray  # (S,) reference objective (obstacle samples), NaN where there is none
    socp: np.ndarray  # (S,) the same for obstacle-free samples (the SOCP optimum), else NaN
    obstacle_free: np.ndarray  # (S,) bool
    independent: bool  # references of reference/multistart.py (False: the file's are cold + warm starts)


def load_stored(path: Path | str = STORED) -> StoredSuite:
    """Stored references, matched to the built-in suite's scenes by name (inputs checked)."""
    from reference.suite import builtin_suite

    records = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    samples = max(len(r.get("samples", [])) for r in records)
    specs = {s.name: s for s in builtin_suite(samples_per_scene=samples)}
    names, beh, idx, ref, soc, free, used, independent = [], [], [], [], [], [], [], []
    for rec in records:
        if not rec.get("samples"):
            continue
        spec = specs[rec["scene"]]
        used.append(spec)
        for s in rec["samples"]:
            p = np.asarray(s["behaviour"], np.float64)
            if not np.allclose(p, spec.behaviour[s["index"]], rtol=0, atol=1e-12):
                raise ValueError(f"{path}: scene {rec['scene']} sample {s['index']} does not match the suite")
            names.append((rec["scene"], s["index"]))
            beh.append(p)
            idx.append(len(used) - 1)
            r = s.get("reference_objective")
            r = np.nan if r is None else float(r)
            free.append(bool(rec["obstacle_free"]))
            independent.append("reference" in s)
            if free[-1] and not independent[-1]:  # a file of the earlier design: its SOCP optimum
                r = float(s.get("socp", {}).get("objective", np.nan) or np.nan)
            ref.append(np.nan if free[-1] else r)
            soc.append(r if free[-1] else np.nan)
    if len(set(independent)) > 1:
        raise ValueError(f"{path}: records of two reference designs")
    return StoredSuite(names, np.stack(beh), np.asarray(idx), used, np.asarray(ref), np.asarray(soc),
                       np.asarray(free), bool(independent[0]))


def suite_inputs(suite: StoredSuite):
    """(xi* (S, 2n), batched Scene) of the stored suite, float64 (call under jax.enable_x64)."""
    import jax
    import jax.numpy as jnp

    from diffproj.qp import BehaviouralQP
    from diffproj.scene import Scene

    scenes = Scene(*[jnp.asarray(np.stack([np.asarray(getattr(sp.scene, f), np.float64)
                                           for sp in suite.specs])[suite.scene_index]) for f in Scene._fields])
    xs = jax.vmap(lambda pp, e: BehaviouralQP().solve(pp, e))(jnp.asarray(suite.behaviour), scenes.ego)
    return xs, scenes


class Projected(NamedTuple):
    """The JAX side on the stored suite: xi (S, 2n) float64 answers, xi_star (S, 2n) their
    anchors, iterations (S,) used."""

    xi: np.ndarray
    xi_star: np.ndarray
    iterations: np.ndarray


def project_suite(suite: StoredSuite, config, *, mode: str = "run") -> Projected:
    """The JAX projection of every stored sample, float64, one vmapped batch. ``mode``: "run"
    (config.admm.iterations fixed), "polish" (``run_polished``: the per-sample polish, compare's
    ``--solver diffproj-polish-local``), "solve" (stops on tolerance, cap 3x) or "paper"
    (the paper's fixed-point iteration, reference/paper.py, NumPy, one sample at a time)."""
    import jax

    from diffproj.projection import ProjectionSolver
    from diffproj.projection.polish import run_polished

    with jax.enable_x64(True):
        solver = ProjectionSolver(config)
        xs, scenes = suite_inputs(suite)
        its = np.full(xs.shape[0], config.admm.iterations)
        if mode == "run":
            out = jax.jit(jax.vmap(lambda x, s: solver.run(x, s)))(xs, scenes)
        elif mode == "polish":
            out = jax.jit(jax.vmap(lambda x, s: run_polished(solver, x, s)[0]))(xs, scenes)
        elif mode == "paper":
            from diffproj.scene import Scene

            from .paper import paper_projection

            x64 = np.asarray(xs, np.float64)
            fields = [np.asarray(getattr(scenes, f)) for f in Scene._fields]
            xi = np.stack([paper_projection(x64[i][None], Scene(*(f[i] for f in fields)), config.admm.iterations,
                                            config)[0] for i in range(x64.shape[0])])
            return Projected(xi, x64, its)
        else:
            out = jax.jit(jax.vmap(lambda x, s: solver.solve(x, s)))(xs, scenes)
            its = np.asarray(out.iterations)
        return Projected(np.asarray(out.xi, np.float64), np.asarray(xs, np.float64), its)


def scores(suite: StoredSuite, xi, xi_star, *, config=None, dtype: str = "float64") -> dict[str, Any]:
    """compare's criteria on stored references, as counts (and shares): an answer is
    converged when the judge (verify/judge.py, ``dtype`` bounds) finds it feasible; headline:
    obstacle samples with a reference, converged and within IPOPT_OBJECTIVE_RATIO of it;
    obstacle-free: converged and within SOCP_OBJECTIVE_GAP of the SOCP optimum."""
    from diffproj.config import ProjectionConfig

    from verify.judge import judge

    from .scoring import within_ratio

    config = config or ProjectionConfig()
    xi, xi_star = np.asarray(xi, np.float64), np.asarray(xi_star, np.float64)
    verdicts = [judge(x, suite.specs[k].scene, config, dtype=dtype, xi_star=s)
                for x, s, k in zip(xi, xi_star, suite.scene_index)]
    conv = np.array([v.feasible for v in verdicts])
    objective = np.array([v.objective for v in verdicts])
    solved = ~suite.obstacle_free & np.isfinite(suite.reference)
    within = np.array([within_ratio(o, r) for o, r in zip(objective, suite.reference)])
    free = suite.obstacle_free & np.isfinite(suite.socp)
    gap = (objective - suite.socp) / np.maximum(1.0, suite.socp)
    free_ok = conv & (gap <= TOL.SOCP_OBJECTIVE_GAP)
    headline = int(np.sum((conv & within)[solved]))
    return {
        "obstacle_samples_with_reference": int(solved.sum()),
        "headline": headline,
        "headline_fraction": headline / max(1, int(solved.sum())),
        "converged": int(np.sum(conv[solved])),
        "converged_fraction": float(np.mean(conv[solved])),
        "within_given_converged": float(np.mean(within[solved & conv])) if (solved & conv).any() else None,
        "obstacle_free_samples": int(free.sum()),
        "obstacle_free_passing": int(np.sum(free_ok[free])),
        "obstacle_free_pass_fraction": float(np.mean(free_ok[free])) if free.any() else None,
        "failing": [suite.names[i] for i in np.flatnonzero(solved & ~(conv & within))],
    }
