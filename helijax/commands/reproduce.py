"""`helijax reproduce`: run the paper's whole study and write a report (issue 7)."""

from helijax.errors import HelijaxError


def register(sub):
    p = sub.add_parser("reproduce", help="run the paper's whole study and write a report (issue 7)")
    p.set_defaults(run=run)


def run(args):
    raise HelijaxError("'reproduce' is not implemented yet")
