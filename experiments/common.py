"""The flags every study experiment shares, and the call that runs one."""

import argparse

from helijax import configs


def run(experiment, doc: str, argv=None) -> int:
    """Parse the shared flags and call ``experiment(config, seed=, recipe=, data_dir=, out_dir=, cache_root=)``."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--config", default="paper", choices=sorted(configs.CONFIGS), help="study config (grid, steps)")
    p.add_argument("--seed", type=int, default=0, help="seed of the data, split and every model")
    p.add_argument("--recipe", default="fast", choices=("fast", "paper"), help="ReLU training recipe")
    p.add_argument("--data", default=None, help="dataset directory (default: the simulator's preset)")
    p.add_argument("--out", default="reports", help="output directory for the JSON and PNG")
    p.add_argument("--cache", default="data", help="where simulated data sets are cached")
    a = p.parse_args(argv)
    experiment(configs.get(a.config), seed=a.seed, recipe=a.recipe, data_dir=a.data, out_dir=a.out,
               cache_root=a.cache)
    return 0
