"""Score the JAX projection on the built-in suite against *stored* Ipopt references.

``python -m reference.compare --json docs/figures/compare_full.jsonl`` records, per suite
sample, the behavioural input and Ipopt's multi-start reference objective (the lower of
the successful cold start at xi* and warm start at the JAX answer), and the SOCP optimum
of obstacle-free samples. Re-solving Ipopt takes minutes; the JAX side takes seconds. This
module re-runs only the JAX side, so that a solver variant (or a regression) can be judged
on the same 216 problems in seconds: by the default test suite, and by
``benchmarks/rho_growth.py``.
"""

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
    reference: np.ndarray  # (S,) multi-start Ipopt objective, NaN where Ipopt solved neither
    socp: np.ndarray  # (S,) SOCP optimum of obstacle-free samples, else NaN
    obstacle_free: np.ndarray  # (S,) bool


def load_stored(path: Path | str = STORED) -> StoredSuite:
    """Stored references, matched to the built-in suite's scenes by name (inputs checked)."""
    from reference.suite import builtin_suite

    records = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    samples = max(len(r.get("samples", [])) for r in records)
    specs = {s.name: s for s in builtin_suite(samples_per_scene=samples)}
    names, beh, idx, ref, soc, free, used = [], [], [], [], [], [], []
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
            ref.append(np.nan if r is None else float(r))
            so = s.get("socp", {}).get("objective")
            soc.append(np.nan if so is None else float(so))
            free.append(bool(rec["obstacle_free"]))
    return StoredSuite(names, np.stack(beh), np.asarray(idx), used, np.asarray(ref), np.asarray(soc),
                       np.asarray(free))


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


def project_suite(suite: StoredSuite, config, *, mode: str = "run") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(objective (S,), c_res (S,), iterations (S,)) of the JAX projection, float64.
    ``mode``: "run" (config.iterations fixed), "polish" (``run_polished``: compare's
    default solver) or "solve" (stops on tolerance, cap 3x)."""
    import jax

    from diffproj.projection import ProjectionSolver

    with jax.enable_x64(True):
        solver = ProjectionSolver(config)
        xs, scenes = suite_inputs(suite)
        its = np.full(xs.shape[0], config.iterations)
        if mode == "run":
            out = jax.jit(jax.vmap(lambda x, s: solver.run(x, s)))(xs, scenes)
        elif mode == "polish":
            out = jax.jit(jax.vmap(lambda x, s: solver.run_polished(x, s)[0]))(xs, scenes)
        else:
            out = jax.jit(jax.vmap(lambda x, s: solver.solve(x, s)))(xs, scenes)
            its = np.asarray(out.iterations)
        xi = np.asarray(out.xi)
        obj = 0.5 * np.sum((xi - np.asarray(xs)) ** 2, axis=1)
        return obj, np.asarray(out.residual.total), its


def scores(suite: StoredSuite, objective: np.ndarray, residual: np.ndarray, tol: float) -> dict[str, Any]:
    """compare's criteria on stored references: headline share (obstacle samples with a
    reference: converged and within IPOPT_OBJECTIVE_RATIO), converged share, and the
    obstacle-free share meeting the SOCP objective gap with c_res <= tol."""
    conv = residual <= tol
    solved = ~suite.obstacle_free & np.isfinite(suite.reference)
    within = objective <= TOL.IPOPT_OBJECTIVE_RATIO * suite.reference
    free = suite.obstacle_free & np.isfinite(suite.socp)
    gap = (objective - suite.socp) / np.maximum(1.0, suite.socp)
    free_ok = conv & (gap <= TOL.SOCP_OBJECTIVE_GAP)
    return {
        "obstacle_samples_with_reference": int(solved.sum()),
        "headline_fraction": float(np.mean((conv & within)[solved])),
        "converged_fraction": float(np.mean(conv[solved])),
        "within_given_converged": float(np.mean(within[solved & conv])) if (solved & conv).any() else None,
        "obstacle_free_samples": int(free.sum()),
        "obstacle_free_pass_fraction": float(np.mean(free_ok[free])) if free.any() else None,
    }
