"""`make sweep-horizon`: validation RMS of the lag models and relu-net against the horizon H.

The grid lives in helijax.configs; the work in helijax.sweeps.run_horizon.
"""

from experiments import common
from helijax import sweeps


def main(argv=None) -> int:
    return common.run(sweeps.run_horizon, __doc__, argv)


if __name__ == "__main__":
    raise SystemExit(main())
