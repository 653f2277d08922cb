"""`helijax fit`: fit a model to a data set (issues 5, 6)."""

from helijax.errors import HelijaxError


def register(sub):
    p = sub.add_parser("fit", help="fit a model to a data set (issues 5, 6)")
    p.set_defaults(run=run)


def run(args):
    raise HelijaxError("'fit' is not implemented yet")
