"""`helijax evaluate`: evaluate a fitted model, write metrics.json (issue 5)."""

from helijax.errors import HelijaxError


def register(sub):
    p = sub.add_parser("evaluate", help="evaluate a fitted model, write metrics.json (issue 5)")
    p.set_defaults(run=run)


def run(args):
    raise HelijaxError("'evaluate' is not implemented yet")
