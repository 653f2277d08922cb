"""`make sweep-hidden-units`: train/validation RMS against hidden units N (paper Fig. 6).

The grid lives in helijax.configs; the work in helijax.sweeps.run_hidden_units.
"""

from experiments import common
from helijax import sweeps


def main(argv=None) -> int:
    return common.run(sweeps.run_hidden_units, __doc__, argv)


if __name__ == "__main__":
    raise SystemExit(main())
