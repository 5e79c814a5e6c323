"""How much of each attribute the stored features carry: linear probes on a synthetic benchmark's store.

The probes themselves are `snare_features.producers.synth.probe` (see its docstring); this prints their table:
held-out accuracy (val and test objects or entries), the majority-class rate beside it, and the number of
held-out examples, with the one-sided part split into the views that show it and those that hide it.

    python benchmarks/probe.py --benchmark demo_out/benchmark --store demo_out/features.zarr
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from snare_features.errors import SnareFeatError
from snare_features.producers.synth.probe import format_probes, probe_store


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--benchmark", type=Path, default=Path("demo_out/benchmark"))
    parser.add_argument("--store", default="demo_out/features.zarr")
    parser.add_argument("--encoder", default=None)
    parser.add_argument("--no-texts", action="store_true", help="image probes only")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    rows = probe_store(args.benchmark, args.store, args.encoder, texts=not args.no_texts)
    print(format_probes(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    try:
        main()
    except (SnareFeatError, OSError, KeyError, ValueError) as error:  # one line, not a traceback
        raise SystemExit(f"error: probe: {error}") from None
