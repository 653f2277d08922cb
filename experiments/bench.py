"""`make bench`: run every benchmark side by side in one process and write JSON.

Each module in ``experiments/benchmarks/`` exposes ``run(quick: bool) -> dict``
(medians, ratios, units in the keys); those that time or check a fitted relu-net
(``relu_compress``, ``mpc``) also take ``relu_run``, the run given by ``--relu-run``.
Results go to ``OUT/bench.json`` with the machine description, so numbers are only compared within one file.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import os
import platform
import sys
import time

from helijax import outputs
from helijax.errors import HelijaxError

# module names under experiments.benchmarks, run in this order
BENCHMARKS = ("import_stanford", "import_logs", "simulate", "relu_step", "baselines", "rollout", "relu_compress", "mpc",
              "time_to_accuracy")


def machine() -> dict:
    import jax

    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        "device_kind": jax.devices()[0].device_kind,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench", help="output directory for bench.json (new, or an earlier "
                        "benchmark result replaced with --overwrite)")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier benchmark result at --out")
    parser.add_argument("--only", nargs="*", default=None, help="run only these benchmarks")
    parser.add_argument("--quick", action="store_true", help="small sizes (a smoke run, not for quoting)")
    parser.add_argument("--relu-run", default=None, help="a fitted relu-net run to compress and time (default: a "
                        "short fit made by the benchmark)")
    args = parser.parse_args(argv)
    if args.relu_run and not os.path.isfile(os.path.join(args.relu_run, "model.json")):
        parser.error(f"--relu-run {args.relu_run}: not a fitted run (no model.json)")
    try:  # the rule of every command: refuse --out before any work, write a temporary sibling, rename it
        outputs.check_target(args.out, "bench", overwrite=args.overwrite)
        with outputs.staged(args.out, "bench", overwrite=args.overwrite) as tmp:
            _run_all(args, tmp)
    except HelijaxError as e:
        print(f"bench: error: {e}", file=sys.stderr)
        return 2
    print(f"[bench] wrote {os.path.join(args.out, 'bench.json')}")
    return 0


def _run_all(args, out_dir: str) -> None:
    """Every benchmark asked for, its figures and ``bench.json`` written into ``out_dir``."""
    results = {"machine": machine(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "results": {}}
    for name in args.only or BENCHMARKS:
        print(f"[bench] {name} ...", flush=True)
        t0 = time.perf_counter()
        bench = importlib.import_module(f"experiments.benchmarks.{name}")
        params = inspect.signature(bench.run).parameters
        extra = {"relu_run": args.relu_run} if "relu_run" in params else {}
        if "out_dir" in params:  # benchmarks that draw a figure put it beside bench.json
            extra["out_dir"] = out_dir
        results["results"][name] = bench.run(quick=args.quick, **extra)
        results["results"][name]["bench_wall_s"] = time.perf_counter() - t0
        print(json.dumps(results["results"][name], indent=1), flush=True)
    with open(os.path.join(out_dir, "bench.json"), "w") as fh:
        json.dump(results, fh, indent=1)


if __name__ == "__main__":
    raise SystemExit(main())
