"""`make mpc-diagnosis`: why MPC loses flights with a model — its stick rates and its f along a lost flight.

Flies the report's MPC cut (``--config paper``: flips and funnel) with every RUN, no
baselines and no ideal row, then writes to OUT (default reports/mpc-diagnosis-seed<S>):

* ``diagnosis.json``: per row, the MPC scores, the share of control steps whose
  |u̇| lies outside its model's training range, the largest |u̇| per stick, and,
  along the shown flight, the RMS of the model's f against f̃ of the true states
  (whole flight, and its last second inside the envelope);
* ``mpc_diagnosis.png`` (:func:`helijax.plots.mpc_diagnosis`): that flight for
  every row — the model's fv_z against f̃, and |u̇| per stick against the data's
  largest. The flight shown is ``--flight``, else the first one the first row
  that lost any lost after the longest time inside.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np

from helijax import configs, mpc, outputs, plots
from helijax.commands import mpc as mpc_command
from helijax.commands.common import nonnegative_int
from helijax.errors import HelijaxError
from helijax.fitted import load_model
from helijax.mpc import diagnosis, guards


def fly(run_dirs, config: configs.MpcConfig, seed: int, progress: bool):
    """Every run's controller on ``config``'s flights: ``(models, ranges, block, flights)``."""
    models, ranges, cache = {}, {}, {}
    for run_dir, row in zip(run_dirs, mpc_command.row_names(run_dirs), strict=True):
        prepared = mpc_command.run_data(run_dir, cache)
        if prepared is None:
            raise HelijaxError(f"{run_dir}: the data the run was fitted on is not here; the diagnosis needs it")
        models[row] = mpc_command.controller_model(run_dir, load_model(run_dir), config, prepared)
        ranges[row] = guards.data_range(prepared.splits["train"], config.guard)
    block, flights = mpc.evaluate_models(models, config, seed=seed, ideal=False, progress=progress, ranges=ranges)
    return models, ranges, block, flights


def shown_flight(flights: dict, choice: int | None) -> int:
    """``choice``, else the lost flight that stayed inside longest, of the first row that lost any."""
    if choice is not None:
        return choice
    for fl in flights.values():
        lost = np.flatnonzero(~np.all(fl.alive, axis=1))
        if lost.size:
            return int(lost[np.argmax(diagnosis.inside_steps(fl.alive[lost]))])
    return 0


def panel(model, fl, e: int, u_trim, rng, controls) -> tuple[dict, dict]:
    """The figure's panel of flight ``e`` and its f errors."""
    n = int(diagnosis.inside_steps(fl.alive[e : e + 1])[0])
    t, f_hat, f_true = diagnosis.f_along(model, fl.states[e, : n + 1], fl.sticks[e, :n], fl.dt)
    rates = np.abs(diagnosis.stick_rates(fl.sticks[e : e + 1, :n], np.asarray(u_trim), fl.dt)[0])
    last = t >= t[-1] - 1.0 if t.size else t.astype(bool)
    err = {"f_rms": np.sqrt(np.mean((f_hat - f_true) ** 2, axis=0)).tolist() if t.size else None,
           "f_rms_last_1s": np.sqrt(np.mean((f_hat[last] - f_true[last]) ** 2, axis=0)).tolist() if t.size else None}
    lost = None if np.all(fl.alive[e]) else n * fl.dt
    return ({"t": t, "f_hat": f_hat, "f_true": f_true, "rate_t": np.arange(n) * fl.dt, "rates": rates,
             "data_rate": diagnosis.data_rate(rng), "controls": controls, "lost_s": lost}, err)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", metavar="RUN", help="run directories written by 'helijax fit' or reproduce")
    p.add_argument("--config", default="paper", choices=sorted(configs.CONFIGS),
                   help="MPC settings: paper (the report's cut: flips and funnel) or tiny (CI)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of every flight's draws")
    p.add_argument("--flight", type=nonnegative_int, default=None, help="the flight shown (default: the first lost)")
    p.add_argument("--guard", nargs="+", default=None, choices=mpc_command.GUARDS, metavar="GUARD",
                   help="as helijax mpc --guard (default: the report's)")
    p.add_argument("--out", default=None, help="output directory (default: reports/mpc-diagnosis-seed<S>)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier diagnosis at --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    out = a.out or os.path.join("reports", f"mpc-diagnosis-seed{a.seed}")
    try:
        config = dataclasses.replace(configs.get(a.config).mpc, baselines=())
        if a.guard is not None:
            config = dataclasses.replace(config, guard=mpc_command.guard_of(a.guard, config.guard.rate_quantile))
        outputs.check_target(out, "mpc-diagnosis", overwrite=a.overwrite)
        models, ranges, block, flights = fly(a.runs, config.validate(), a.seed, not a.quiet)
        e = shown_flight(flights, a.flight)
        panels, rows = {}, {}
        for row, fl in flights.items():
            if e >= fl.states.shape[0]:
                raise HelijaxError(f"--flight {e}: there are {fl.states.shape[0]} flights")
            panels[row], err = panel(models[row], fl, e, block["u_trim"], ranges[row], models[row].controls)
            rows[row] = {"all_tasks_cost": block["rows"][row]["all"], "outside_data": block["rows"][row]
                         .get("outside_data"), "shown_flight": e, **err}
        with outputs.staged(out, "mpc-diagnosis", overwrite=a.overwrite) as tmp:
            plots.mpc_diagnosis(panels, os.path.join(tmp, "mpc_diagnosis.png"))
            with open(os.path.join(tmp, "diagnosis.json"), "w") as fh:  # last: it marks a complete directory
                json.dump(outputs.jsonable({"runs": [os.path.abspath(r) for r in a.runs], "seed": a.seed,
                                            "config": dataclasses.asdict(config), "rows": rows}), fh, indent=1)
    except HelijaxError as err:
        print(f"{p.prog}: error: {err}", file=sys.stderr)
        return 2
    for row, r in rows.items():
        share = np.mean(r["outside_data"]["rate_outside_share"]) if r["outside_data"] else float("nan")
        print(f"{row}: cost {r['all_tasks_cost'][0]:.2f}, u̇ outside the data on {share:.0%} of steps, "
              f"f RMS along flight {e}: {np.round(r['f_rms'], 2).tolist() if r['f_rms'] else '-'}")
    print(f"wrote {os.path.join(out, 'diagnosis.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
