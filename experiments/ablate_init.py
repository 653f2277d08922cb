"""`make ablate-init`: gaussian vs exemplar initialisation of the ReLU units (paper Section V-C, Fig. 4).

The grid lives in helijax.configs; the work in helijax.sweeps.run_init.
"""

from experiments import common
from helijax import sweeps


def main(argv=None) -> int:
    return common.run(sweeps.run_init, __doc__, argv)


if __name__ == "__main__":
    raise SystemExit(main())
