"""Roofline of the projection: its time per iteration against this machine's compute and
memory limits.

    python benchmarks/roofline.py [--batch 1000] [--iterations 100] [--repeats 10]
                                  [--out benchmarks/results/roofline.json]

Measured in one process, on every host CPU device at once (one per core,
``diffproj.configure_cpu``), float32:

- **peak compute**: a 1024 x 1024 x 1024 matrix product on each device, concurrently
  (``jax.shard_map``): 2 n^3 flops per device per call;
- **memory bandwidth**: ``x <- x + 1`` repeated in one compiled loop over 256 KiB, 4 MiB,
  16 MiB and 256 MiB per device, concurrently: 8 bytes per element and pass (one read, one
  write), i.e. within L2, within an 8 MiB L3, within a 32 MiB L3 and beyond every cache of the
  hosts measured;
- **the projection**: ``project_batch`` in planner mode (``history=False``) at
  ``--batch`` x ``--iterations`` on the built-in four-lane-dense scene, the default grid's
  inputs, as ``benchmarks/projection.py --no-history`` times it; per iteration = median / iterations;
- **work per iteration**: XLA's cost analysis (flops, bytes accessed) of one compiled ADMM
  iteration (``projection.iteration.iterate``) on the whole batch, the loop body without the
  loop. "Bytes accessed" sums every fused kernel's operands and outputs: the traffic if
  nothing stayed in cache between kernels.

The compute bound is flops / peak, the memory bound bytes / bandwidth at each measured level;
the level that applies is the first whose working set holds the loop's carry (iterate and
duals) per device. The larger of the compute bound and that memory bound is the better bound,
and the table gives the projection's time as a multiple of each. Transcendental operations (the reciprocal square
roots of the obstacle and norm-bound steps) are counted by XLA apart from flops and are not
in the compute bound.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

import numpy as np

from timing import time_calls, time_once  # benchmarks/timing.py


def _concurrent(fn, arrays):
    """``fn`` on each device's slice of ``arrays`` (leading axis = devices), concurrently."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.devices()
    mesh = Mesh(np.asarray(devices), ("d",))
    spec = PartitionSpec("d")
    placed = [jax.device_put(a, NamedSharding(mesh, spec)) for a in arrays]
    mapped = jax.jit(jax.shard_map(lambda *a: fn(*(x[0] for x in a))[None], mesh=mesh,
                                   in_specs=(spec,) * len(arrays), out_specs=spec))
    return mapped, placed


def peak_flops(repeats: int, n: int = 1024) -> dict:
    """float32 matrix-product rate, all devices at once (flop/s)."""
    import jax
    import jax.numpy as jnp

    d = len(jax.devices())
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((d, n, n)), jnp.float32)
    b = jnp.asarray(rng.standard_normal((d, n, n)), jnp.float32)
    fn, args = _concurrent(lambda x, y: x @ y, [a, b])
    jax.block_until_ready(fn(*args))
    times = time_calls(fn, *args, repeats=repeats)
    med = float(np.median(times))
    return {"n": n, "devices": d, "median_s": med, "flops_per_s": 2.0 * n ** 3 * d / med}


def bandwidth(repeats: int, kib: int) -> dict:
    """Bytes per second of x <- x + 1 over ``kib`` KiB of float32 per device, all devices at
    once, repeated inside one compiled loop (so small arrays stay in cache and no call
    overhead or fresh output buffer is timed)."""
    import jax
    import jax.numpy as jnp

    d = len(jax.devices())
    size = kib * 1024 // 4
    passes = max(4, int(2 ** 30 // (8 * size)))  # about 1 GiB of traffic per call
    x = jnp.zeros((d, size), jnp.float32)
    fn, args = _concurrent(lambda v: jax.lax.fori_loop(0, passes, lambda i, a: a + 1.0, v), [x])
    jax.block_until_ready(fn(*args))
    times = time_calls(fn, *args, repeats=repeats)
    med = float(np.median(times))
    return {"kib_per_device": kib, "passes": passes, "devices": d, "median_s": med,
            "bytes_per_s": 8.0 * size * passes * d / med}


# working sets of the bandwidth measurement: within a 1 MiB L2, within an 8 MiB shared L3 (the
# AVX2 host), within a 32 MiB L3 (the AVX-512 host), and far beyond every cache
BANDWIDTH_KIB = (256, 4096, 16384, 262144)


def projection_work(batch: int, iterations: int, repeats: int) -> dict:
    """The projection's planner-mode time and XLA's cost of one iteration on the batch."""
    import jax
    import jax.numpy as jnp

    from diffproj.behaviour import default_grid
    from diffproj.config import ProjectionConfig
    from diffproj.projection import ProjectionSolver, project_batch
    from diffproj.projection.iteration import iterate, pack
    from diffproj.projection.problem import build_problem
    from diffproj.qp import BehaviouralQP
    from diffproj.scene_json import builtin_scenes

    spec = next(s for s in builtin_scenes() if s.name == "four-lane-dense")
    grid = default_grid(spec.scene, batch)
    p = jnp.asarray(np.tile(grid, (int(np.ceil(batch / grid.shape[0])), 1))[:batch], jnp.float32)
    scene = spec.scene.astype(jnp.float32)
    xi_star = BehaviouralQP().solve(p, scene.ego)
    solver = ProjectionSolver(ProjectionConfig().updated(iterations=iterations, history=False))

    run = jax.jit(lambda x, s: project_batch(solver, x, s))
    compiled, compile_s = time_once(run.lower(xi_star, scene).compile)
    jax.block_until_ready(compiled(xi_star, scene))
    times = time_calls(compiled, xi_star, scene, repeats=repeats)
    med = float(np.median(times))

    def body(x, c, y, s):
        prob = build_problem(solver, x, scene)
        return iterate(solver, prob, c, y, s)[:2]

    def start(x):
        state = solver.init(x, scene)
        prob = build_problem(solver, x, scene)
        return state.xi.reshape(2, -1), pack(solver, state.dual, prob, solver.penalty_factor(0, iterations))

    c0, y0 = jax.vmap(start)(xi_star)
    one = jax.jit(jax.vmap(body, in_axes=(0, 0, 0, None))).lower(xi_star, c0, y0, jnp.float32(1.0)).compile()
    carry_bytes = sum(a.nbytes for a in jax.tree_util.tree_leaves((c0, y0)))
    cost = one.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return {"batch": batch, "iterations": iterations, "scene": spec.name, "compile_s": compile_s,
            "run_median_s": med, "run_min_s": float(np.min(times)), "per_iteration_s": med / max(iterations, 1),
            "flops_per_iteration": float(cost.get("flops", 0.0)),
            "transcendentals_per_iteration": float(cost.get("transcendentals", 0.0)),
            "bytes_per_iteration": float(cost.get("bytes accessed", 0.0)),
            "carry_bytes_per_device": carry_bytes / len(jax.devices())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default="benchmarks/results/roofline.json")
    args = ap.parse_args(argv)
    if args.batch < 1 or args.iterations < 1 or args.repeats < 1:
        print("roofline.py: --batch, --iterations and --repeats must be >= 1", file=sys.stderr)
        return 2

    import jax

    from diffproj.io import atomic_write_json

    peak = peak_flops(args.repeats)
    bws = [bandwidth(args.repeats, kib) for kib in BANDWIDTH_KIB]
    work = projection_work(args.batch, args.iterations, args.repeats)
    t = work["per_iteration_s"]
    t_compute = work["flops_per_iteration"] / peak["flops_per_s"]
    # the memory bound at the bandwidth of memory beyond the caches and at that of the cache
    # levels (the batch's working set decides which applies; both are printed)
    t_memory = {f"{b['kib_per_device']} KiB": work["bytes_per_iteration"] / b["bytes_per_s"] for b in bws}
    # the level whose measured working set first holds the loop's carry per device
    level = next((k for k in BANDWIDTH_KIB if 1024 * k >= work["carry_bytes_per_device"]), BANDWIDTH_KIB[-1])
    t_level = t_memory[f"{level} KiB"]
    bound = max(t_compute, t_level)
    result = {
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpu_count": os.cpu_count(), "jax": jax.__version__, "devices": len(jax.devices()),
                    "python": sys.version.split()[0]},
        "peak": peak, "bandwidth": bws, "projection": work,
        "compute_bound_s": t_compute, "memory_bound_s": t_memory,
        "time_over_compute_bound": t / t_compute if t_compute else None,
        "time_over_memory_bound": {k: t / v for k, v in t_memory.items() if v},
        "memory_level_kib": level,
        "time_over_better_bound": t / bound if bound else None,
    }
    atomic_write_json(Path(args.out), result)
    print(f"devices {len(jax.devices())}; peak {peak['flops_per_s'] / 1e9:.1f} GFLOP/s (float32 matmul); bandwidth "
          + ", ".join(f"{b['bytes_per_s'] / 1e9:.1f} GB/s at {b['kib_per_device']} KiB per device" for b in bws))
    print(f"projection {args.batch} x {args.iterations}, float32, planner mode: {1e3 * work['run_median_s']:.1f} ms, "
          f"{1e3 * t:.3f} ms per iteration")
    print(f"per iteration: {work['flops_per_iteration']:.3g} flops, {work['transcendentals_per_iteration']:.3g} "
          f"transcendentals, {work['bytes_per_iteration']:.3g} bytes accessed; the loop's carry "
          f"(iterate and duals) {work['carry_bytes_per_device'] / 2 ** 20:.1f} MiB per device")
    print(f"{'bound':18s} {'ms/iter':>9s} {'time / bound':>13s}")
    print(f"{'compute':18s} {1e3 * t_compute:9.3f} {t / t_compute:13.1f}")
    for k, v in t_memory.items():
        print(f"{'memory ' + k:18s} {1e3 * v:9.3f} {t / v:13.1f}")
    print(f"the carry ({work['carry_bytes_per_device'] / 2 ** 20:.1f} MiB per device) streams at the {level} KiB "
          f"bandwidth: the projection takes {t / bound:.1f}x the better bound "
          f"({'compute' if t_compute >= t_level else f'memory at {level} KiB'})")
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
