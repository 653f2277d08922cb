"""Fitting the ReLU Network Model (Eq. 6): the base, the plan where the recipe has a budget, the loop, the check.

:func:`fit` runs block 1 of the descent (:mod:`.relu_data`), plans N and the steps
where the recipe asks (:mod:`.relu_budget`), trains the six heads with the one
loop (:mod:`.loop`, stepping :mod:`.relu_step`) and switches off any head that is
worse than its base on validation.

Axis legend: H heads (6).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from helijax.configs import ReluRecipe
from helijax.errors import HelijaxError
from helijax.models import linear, one_step_rms, relu
from helijax.training import parallel, relu_budget, relu_data, relu_step
from helijax.training.loop import FitReport, Schedule, train
from helijax.training.relu_step import TrainData


class Trainer:
    """relu-net for :func:`helijax.training.loop.train`: six heads, chosen head by head."""

    def __init__(self, recipe: ReluRecipe, data: TrainData, val: TrainData | None, mesh=None, l2_H=None,
                 deadline_s: float | None = None, stop_step: int | None = None):
        self.recipe, self.data, self.val, self.mesh, self.l2_H = recipe, data, val, mesh, l2_H
        advice = "Lower the learning rate (--learning-rate)" + ("" if recipe.name == "fast" else
                                                                 " or use --recipe fast")
        self.schedule = Schedule(name="relu-net", steps=recipe.steps, chunk=recipe.chunk,
                                 eval_every=recipe.eval_every, checkpoint_every=recipe.checkpoint_every,
                                 max_to_keep=recipe.max_to_keep, groups=relu.NUM_HEADS,
                                 patience=recipe.patience or None, deadline_s=deadline_s, stop_step=stop_step,
                                 retries=recipe.retries, advice=advice + ".")
        self.has_validation = val is not None

    @property
    def learning_rate(self) -> float:
        return self.recipe.learning_rate

    def backed_off(self) -> "Trainer":
        """The same run at ``recipe.backoff`` × its learning rate (the loop rewinds it after a blow-up)."""
        recipe = dataclasses.replace(self.recipe, learning_rate=self.recipe.learning_rate * self.recipe.backoff)
        return Trainer(recipe, self.data, self.val, self.mesh, self.l2_H, self.schedule.deadline_s,
                       self.schedule.stop_step)

    def advance(self, state, run_key, length):
        return relu_step.advance(state, self.data, run_key, self.recipe, length, self.mesh, self.l2_H)

    def place(self, state):
        """Put a restored state where the run's arrays live (every device of the mesh)."""
        if self.mesh is None:
            return state
        return parallel.replicate(self.mesh, state)

    def val_score(self, heads) -> np.ndarray:
        return np.asarray(relu_step.residual_rms(heads, self.val, matmul_dtype=self.recipe.matmul_dtype))

    def summary(self, metrics) -> dict:
        train_rms_H = np.sqrt(np.asarray(metrics["loss"]).mean(0)) * np.asarray(self.data.target_std_H)
        return {"train_rms": train_rms_H.tolist()}



def fit(prepared, recipe: ReluRecipe, key, *, checkpoints=None, progress=True, mesh=None, on_chunk=None,
        plan: dict | None = None):
    """Fit the ReLU Network Model (Eq. 6) to ``prepared``: base first, then the six heads. ``-> (params, FitReport)``.

    Returned ``params`` act on raw windows (standardisation folded in) and hold the
    per-head best-on-validation heads. A planned recipe (a work or wall-clock
    budget) plans N, λ and the steps first (:mod:`.relu_budget`); ``plan``, one
    such fit's record (``model.json``'s ``fit.choice.budget``), is replayed exactly.
    """
    recipe.validate()
    if plan is not None and not recipe.planned:
        raise HelijaxError("a recorded plan replays a planned fit: the recipe must plan (the fast recipe without "
                           "--steps, or --budget-s)")
    started = time.perf_counter()
    base, data, val = relu_data.prepare_data(prepared, recipe)
    key_init, key_run = jax.random.split(key)
    heads = relu_data.init_heads(data, recipe, key_init)
    # keys of the new options are folded from key_init, so runs without them stay bit-identical
    val_train = relu_data.validation_subset(val, recipe, jax.random.fold_in(key_init, 1))
    if mesh is not None:
        parallel.check_batch(mesh, recipe.batch_size)
        data = parallel.replicate(mesh, data)
    if recipe.matmul_dtype != "float32":  # a backend without bf16 matmuls: fp32 (a capability, never a timing)
        probe = relu_budget.truncate(heads, relu_budget.unit_grid(recipe.hidden_units)[-1]) if recipe.planned else heads
        recipe = relu_step.runnable_recipe(recipe, relu_step.init_state(probe, recipe), data, key_run, mesh)
    l2_H, record = None, None
    if recipe.planned:
        planned = relu_budget.plan_budget(heads, data, val_train, val, recipe, jax.random.fold_in(key_init, 2),
                                          key_run, started, checkpoints, mesh, replay=plan)
        recipe, heads, l2_H, record = planned["recipe"], planned["heads"], planned["l2"], planned["record"]
        choice = {"budget": record}
    else:
        heads, choice = relu_data.output_start(heads, data, val_train, recipe, jax.random.fold_in(key_init, 2))
    state = relu_step.init_state(heads, recipe)
    if mesh is not None:
        state = parallel.replicate(mesh, state)
    setup_s = time.perf_counter() - started
    deadline_s, stop_step = _deadline(record, setup_s)
    relu_budget.save_plan(checkpoints, record)
    result = train(Trainer(recipe, data, val_train, mesh, l2_H, deadline_s, stop_step), state, key_run,
                   checkpoints=checkpoints, progress=progress, on_chunk=on_chunk)
    if record is not None:  # where a wall-clock plan's deadline stopped it: what a replay stops at
        record["deadline_step"] = next((h["step"] for h in result.history if h.get("stopped_at_deadline")), None)
    heads = relu.fold_standardisation(result.best_params, data.mean_D, data.inv_std_D, data.target_std_H)
    params, final_val = never_worse_than_base({"base": base, "heads": heads}, prepared.splits.get("val"))
    # chosen on the subsample, scored on the whole split (the fp32 check's numbers)
    best_val = result.best_score if val_train is val else final_val
    report = FitReport(recipe, np.asarray(best_val).tolist(), np.asarray(result.best_step).tolist(),
                       result.history, result.resumed_from, choice, setup_s)
    return params, report


def _deadline(record: dict | None, setup_s: float) -> tuple[float | None, int | None]:
    """``-> (deadline in training seconds, or None; step to stop at, or None)`` of a plan's record.

    A work plan has neither. A wall-clock plan stops at what was left of its budget
    when training began (a resumed run keeps the deadline its plan recorded); a
    replayed plan stops at the step its original stopped at, not on the clock.
    """
    if record is None:
        return None, None
    if record.get("replayed"):
        return None, record.get("deadline_step")
    if record["budget"] == "work":
        return None, None
    if record.get("deadline_s") is None:
        record["deadline_s"] = max(0.0, record["planned_s"] - (setup_s - record["planned_at_s"]))
    return record["deadline_s"], None


def never_worse_than_base(params, val):
    """Switch off (η = 0) every head whose final fp32 model is worse on validation than the base alone.

    ``-> (params, validation RMS per component of the result [6], None without validation)``.

    Selection during training scores in the step's arithmetic (bf16 matmuls, the
    network's standardised units); this last check in fp32 on raw windows makes
    the guarantee exact: each component is at worst its closed-form base.
    """
    if val is None or val.num_examples == 0:
        return params, None
    full = one_step_rms(relu.predict_window, params, val)
    base = one_step_rms(linear.predict_window, params["base"], val)
    worse = jnp.asarray(full > base)
    if not bool(jnp.any(worse)):
        return params, full
    heads = dict(params["heads"], w=jnp.where(worse[:, None], 0.0, params["heads"]["w"]),
                 b=jnp.where(worse, 0.0, params["heads"]["b"]))
    return dict(params, heads=heads), np.minimum(full, base)
