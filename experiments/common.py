"""The flags every study experiment shares, and the call that runs one."""

import argparse
import sys

from helijax import configs
from helijax.commands.common import nonnegative_int
from helijax.errors import HelijaxError
from helijax.sim import cache


def run(experiment, doc: str, argv=None) -> int:
    """Parse the shared flags and call ``experiment(config, seed=, recipe=, data_dir=, out_dir=, ...)``."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--config", default="paper", choices=sorted(configs.CONFIGS), help="study config (grid, steps)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the data, split and every model")
    p.add_argument("--recipe", default=None, choices=("fast", "paper"), help="ReLU training recipe (default fast)")
    p.add_argument("--data", default=None, help="dataset directory (default: the simulator's preset)")
    p.add_argument("--out", default="reports", help="reports root; results go to OUT/<experiment>-<config>-seed<S>")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier result of the same experiment")
    p.add_argument("--cache", default=cache.DEFAULT_ROOT, help="where simulated data sets are cached")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    try:
        experiment(configs.get(a.config), seed=a.seed, recipe=a.recipe, data_dir=a.data, out_dir=a.out,
                   cache_root=a.cache, progress=not a.quiet, overwrite=a.overwrite)
    except HelijaxError as e:
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        return 2
    return 0
