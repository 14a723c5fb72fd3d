"""`./mocap bench [NAME ...] [--json] [--quick]`: the project's benchmarks.

Each benchmark is a module `bench/<name>_bench.py` with `run(quick: bool) -> dict`; the
result of `./mocap bench --json` is one JSON object `{name: result, ...}`.
"""

import importlib
import json
import sys

from ..errors import InputError

BENCHMARKS = ("solver", "capture", "track", "accuracy")


def bench_main(args):
    names = args.names or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise InputError(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(BENCHMARKS)}")
    results = {}
    for name in names:
        try:
            module = importlib.import_module(f".{name}_bench", __package__)
        except ModuleNotFoundError as err:
            if err.name and err.name.endswith(f"{name}_bench"):
                results[name] = {"skipped": "not implemented yet"}
                continue
            raise
        results[name] = module.run(quick=args.quick)
        if not args.json:
            print(f"== {name}", file=sys.stderr)
            print(json.dumps(results[name], indent=2), file=sys.stderr)
    if args.json:
        print(json.dumps(results, indent=2))
    return 0
