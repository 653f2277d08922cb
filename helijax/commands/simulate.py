"""`helijax simulate`: generate a simulator data set (issue 3)."""

from helijax.errors import HelijaxError


def register(sub):
    p = sub.add_parser("simulate", help="generate a simulator data set (issue 3)")
    p.set_defaults(run=run)


def run(args):
    raise HelijaxError("'simulate' is not implemented yet")
