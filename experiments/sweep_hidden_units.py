"""`make sweep-hidden-units`: train/validation RMS against hidden units N (paper Fig. 6).

Declares what to run (the grid lives in helijax.configs) and calls helijax.sweeps.
"""

import argparse

from helijax import configs, sweeps


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="paper", choices=sorted(configs.CONFIGS), help="study config (grid, steps)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--recipe", default="fast", choices=("fast", "paper"), help="ReLU training recipe")
    p.add_argument("--data", default=None, help="dataset directory (default: the simulator's preset)")
    p.add_argument("--out", default="reports", help="output directory for the JSON and PNG")
    p.add_argument("--cache", default="data", help="where simulated data sets are cached")
    a = p.parse_args(argv)
    sweeps.run_hidden_units(configs.get(a.config), seed=a.seed, recipe=a.recipe, data_dir=a.data, out_dir=a.out,
               cache_root=a.cache)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
