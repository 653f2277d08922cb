"""MPC in the loop (issue 13 §3): is a learned dynamics model useful for control?

A receding-horizon controller (gradient shooting through ``Model.rollout``,
:mod:`helijax.mpc.controller`) flies the embedded simulator
(:mod:`helijax.mpc.plant`, the one adapter to it) along the tasks of
:mod:`helijax.mpc.tasks`; :mod:`helijax.mpc.closed_loop` runs the flights and
:mod:`helijax.mpc.evaluate` scores every model on the same flights::

    block, flights = mpc.evaluate_models({"relu-net": helijax.load_model(run)}, configs.paper().mpc)
    print("\\n".join(mpc.mpc_table(block)))
"""

from helijax.mpc.evaluate import (  # noqa: F401
    IDEAL,
    evaluate_models,
    figure_data,
    models_from_fitted,
    mpc_table,
    payload,
    ranking_lines,
)
