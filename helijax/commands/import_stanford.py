"""`helijax import-stanford`: import Stanford helicopter logs into a helijax data set (issue 4)."""

from helijax.errors import HelijaxError


def register(sub):
    p = sub.add_parser("import-stanford", help="import Stanford helicopter logs into a helijax data set (issue 4)")
    p.set_defaults(run=run)


def run(args):
    raise HelijaxError("'import-stanford' is not implemented yet")
