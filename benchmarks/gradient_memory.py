"""Memory of reverse-mode gradients through the projection, with and without checkpointing.

    python benchmarks/gradient_memory.py [--batch 1000] [--iterations 100]

Uses XLA's compiled memory analysis (temporary buffers + arguments + outputs) of
jax.grad of a residual-sum loss w.r.t. the behavioural inputs; nothing is executed, so
it is deterministic and quick. Writes benchmarks/results/gradient_memory.json.
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--out", default="benchmarks/results/gradient_memory.json")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from diffproj.behaviour import default_grid
    from diffproj.config import ProjectionConfig
    from diffproj.io import atomic_write_json
    from diffproj.projection import ProjectionSolver, project_batch
    from diffproj.qp import BehaviouralQP
    from diffproj.scene_json import builtin_scenes

    spec = next(s for s in builtin_scenes() if s.name == "four-lane-dense")
    scene = spec.scene.astype(jnp.float32)
    p = jnp.asarray(default_grid(spec.scene, args.batch), jnp.float32)
    qp = BehaviouralQP()
    out = {"batch": int(p.shape[0]), "iterations": args.iterations, "dtype": "float32"}
    for checkpoint in (False, True):
        solver = ProjectionSolver(ProjectionConfig().updated(iterations=args.iterations, checkpoint=checkpoint))

        def loss(pp):
            st = project_batch(solver, qp.solve(pp, scene.ego), scene)
            return jnp.sum(st.history.total)

        mem = jax.jit(jax.grad(loss)).lower(p).compile().memory_analysis()
        total = mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes
        key = "checkpoint" if checkpoint else "plain"
        out[key] = {"temp_bytes": int(mem.temp_size_in_bytes), "total_bytes": int(total),
                    "total_GiB": total / 2**30}
        print(f"{key:10s} grad memory: {total / 2**30:.3f} GiB (temporaries {mem.temp_size_in_bytes / 2**30:.3f} GiB)")
    atomic_write_json(args.out, out)
    return 0


if __name__ == "__main__":
    from diffproj import configure_cpu

    configure_cpu()  # before the first JAX computation
    sys.exit(main())
