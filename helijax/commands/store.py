"""`helijax store ls|gc`: show and trim the stage store that `helijax reproduce` reuses."""

from __future__ import annotations

import time

from helijax import store
from helijax.commands.common import nonnegative_float
from helijax.sim import cache


def register(sub):
    p = sub.add_parser("store", help="show (ls) or trim (gc) the stage store of reproduce's results")
    p.add_argument("--store", default=None,
                   help=f"the stage store (default ${store.ENV}, else store/ beside --cache)")
    p.add_argument("--cache", default=cache.DEFAULT_ROOT, help="the data cache the default store sits beside")
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    actions.add_parser("ls", help="every entry: key, stage, size, age, last used")
    gc = actions.add_parser("gc", help="remove entries helijax wrote (--older-than DAYS unused, or --all)")
    which = gc.add_mutually_exclusive_group(required=True)
    which.add_argument("--older-than", type=nonnegative_float, metavar="DAYS", help="entries unused for DAYS days")
    which.add_argument("--all", action="store_true", help="every entry")
    p.set_defaults(run=run)


def _age(seconds: float) -> str:
    for unit, size in (("d", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= size:
            return f"{seconds / size:.1f} {unit}"
    return f"{seconds:.0f} s"


def _size(n: int) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} B"


def run(args):
    st = store.Store(args.store or store.default_root(args.cache))
    if args.action == "ls":
        entries, now = st.entries(), time.time()
        print(f"{st.root}: {len(entries)} entries, {_size(sum(e.size for e in entries))}")
        if entries:
            print(f"{'key':64}  {'stage':22} {'size':>9} {'age':>9} {'last used':>10}")
        for e in entries:
            print(f"{e.key}  {e.stage:22} {_size(e.size):>9} {_age(now - e.created):>9} "
                  f"{_age(now - e.last_used):>10}")
        return 0
    removed = st.gc(older_than_days=args.older_than, everything=args.all)
    print(f"{st.root}: removed {len(removed)} entries")
    return 0
