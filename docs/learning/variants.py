"""Keep the summary of one learned_convergence run of docs/learning/variants.sh.

    python docs/learning/variants.py --sampler self-supervised --keep RUN.json OUT.json

OUT.json holds the summary of the grid and of the one learned sampler the variant changes (the
per-scene rows stay in RUN.json), so that docs/driving_tables.py can print the variants'
convergence columns from the repository.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sampler", choices=("supervised", "self-supervised"), required=True)
    ap.add_argument("--keep", nargs=2, metavar=("RUN", "OUT"), required=True)
    args = ap.parse_args(argv)
    run, out = (Path(p) for p in args.keep)
    try:
        stored = json.loads(run.read_text())
        settings = {k: v for k, v in stored["settings"].items() if k != "out"}
        settings["weights"] = {args.sampler: settings["weights"][args.sampler]}
        kept = {"settings": settings, "summary": {k: stored["summary"][k] for k in ("grid", args.sampler)}}
    except (OSError, ValueError, KeyError) as exc:
        print(f"error: {run}: not a learned_convergence output ({exc})", file=sys.stderr)
        return 2
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from diffproj.io import atomic_write_json

    atomic_write_json(out, kept)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
