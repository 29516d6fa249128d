"""The batch split across host CPU devices against one program, side by side in one process.

    python benchmarks/batch_split.py [--batch 1000] [--iterations 100] [--rounds 5]
                                     [--agreement 250 999 1000 4000]
                                     [--out benchmarks/results/batch_split.json]

``project_batch`` splits a batch across the host CPU devices that diffproj asks XLA for (one
per core, ``diffproj/_xla.py``) unless ``ProjectionConfig().updated(shard_batch=False)``. Timing:
float32, the built-in dense four-lane scene, default grid inputs, planner mode; the two
variants are compiled first, then timed in alternation (``--rounds`` rounds of
``--repeats`` calls), so that machine load affects both alike. Agreement: for float32 and
float64 and each batch size in ``--agreement``, how many samples' xi differ between the two
variants after ``--iterations`` iterations, and by how much (the per-device programs are
compiled for a smaller batch, so rounding may differ, and a non-convex iteration can
amplify it). Results are written atomically after every round and every agreement entry.
"""

from __future__ import annotations

import argparse
import sys

from timing import time_calls  # benchmarks/timing.py


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scene", default="four-lane-dense")
    ap.add_argument("--agreement", type=int, nargs="*", default=[250, 999, 1000, 4000])
    ap.add_argument("--out", default="benchmarks/results/batch_split.json")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)  # for the float64 agreement; float32 stays float32
    from diffproj.behaviour import default_grid
    from diffproj.config import ProjectionConfig
    from diffproj.io import atomic_write_json
    from diffproj.projection import ProjectionSolver, _host_shards, project_batch
    from diffproj.qp import BehaviouralQP
    from diffproj.scene_json import builtin_scenes

    spec = next(s for s in builtin_scenes() if s.name == args.scene)

    def inputs(batch, dtype):
        scene = spec.scene.astype(dtype)
        grid = default_grid(spec.scene, batch)
        p = jnp.asarray(np.resize(grid, (batch, grid.shape[1])), dtype)
        return BehaviouralQP().solve(p, scene.ego), scene

    def compiled(split, xi, scene, history=False):
        solver = ProjectionSolver(ProjectionConfig().updated(iterations=args.iterations, history=history, shard_batch=split))
        return jax.jit(lambda x, sc: project_batch(solver, x, sc).xi).lower(xi, scene).compile()

    out = {"batch": args.batch, "iterations": args.iterations, "scene": args.scene,
           "host_devices": len(jax.devices()), "shards_at_batch": _host_shards(args.batch),
           "timing_float32_ms": {}, "agreement": []}
    xi, scene = inputs(args.batch, jnp.float32)
    names = {"one program": False, f"split across {len(jax.devices())} host devices": True}
    fns = {name: compiled(split, xi, scene) for name, split in names.items()}
    times = {name: [] for name in names}
    for _ in range(args.rounds):
        for name, fn in fns.items():
            jax.block_until_ready(fn(xi, scene))
            times[name] += time_calls(fn, xi, scene, repeats=args.repeats)
        out["timing_float32_ms"] = {n: {"median": 1e3 * float(np.median(t)), "min": 1e3 * float(np.min(t)),
                                        "calls": len(t)} for n, t in times.items()}
        atomic_write_json(args.out, out)
    one, split = (out["timing_float32_ms"][n]["median"] for n in names)
    out["ratio_split_to_one"] = split / one
    atomic_write_json(args.out, out)

    for dtype in (jnp.float32, jnp.float64):
        for batch in args.agreement:
            x, sc = inputs(batch, dtype)
            a, b = (np.asarray(compiled(s, x, sc)(x, sc)) for s in (False, True))
            diff = np.abs(a - b).max(axis=1)
            out["agreement"].append({"dtype": np.dtype(dtype).name, "batch": batch, "shards": _host_shards(batch),
                                     "samples_differing": int(np.sum(diff > 0)), "max_abs_diff": float(diff.max()),
                                     "bit_identical": bool(np.array_equal(a, b))})
            atomic_write_json(args.out, out)

    print(f"host devices: {out['host_devices']}; float32, batch {args.batch} x {args.iterations} iterations")
    for n, r in out["timing_float32_ms"].items():
        print(f"  {n:32s} median {r['median']:7.1f} ms  min {r['min']:7.1f} ms")
    print(f"  ratio split / one program: {out['ratio_split_to_one']:.2f}")
    print("agreement of xi (split against one program):")
    for r in out["agreement"]:
        print(f"  {r['dtype']:8s} batch {r['batch']:5d} shards {r['shards']}: "
              f"{r['samples_differing']} samples differ, max {r['max_abs_diff']:.3g}")
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
