"""The one training loop: scan chunks, guards, best-on-validation, checkpoints and resume, for every trainer.

A *trainer* (relu-net, relu-deep, the K-step fine-tune) supplies a schedule and
three functions; everything else is here:

* ``advance(state, run_key, length) -> (state, {"loss": [S] or [S, G]})`` runs
  ``length`` steps of its module-level ``step`` inside one jitted ``lax.scan``.
  The minibatches of a step depend only on the run key, the step number and the
  schedule, so a run resumed from a checkpoint replays exactly the steps an
  uninterrupted run takes and ends bit-identical on the CPU.
* ``val_score(params) -> [G]`` scores trainable params on the validation split
  (lower is better; G groups, e.g. the six heads, each its own sub-problem).
* ``summary(metrics) -> dict`` the train-side numbers of a history entry.

The loop keeps, group by group, the parameters with the lowest validation
score, the untrained start included (for relu-net and relu-deep the start *is*
the closed-form base, η = 0, so a saved model is never worse on validation than
its own base). It stops on a non-finite loss or parameter, keeping the last
finite state, and on a finite blow-up: a validation score over ``VAL_BLOWUP``
times the start's, or a chunk loss over ``LOSS_BLOWUP`` times the lowest so far
for ``BLOWUP_CHUNKS`` chunks in a row; a schedule with ``retries`` instead
rewinds to its last validated or checkpointed state and continues with the
trainer's ``backed_off()`` (a lower rate), recorded in the history. State, best
and history are saved together as orbax checkpoints (:mod:`.checkpoints`).

Nothing here reads the clock to decide anything, except an opt-in
``deadline_s`` (relu-net's ``--budget-s``): without one a run is a function of
its inputs and key, and its parameters are bit-identical on the same machine and
software whatever the load. Elapsed seconds are recorded, never acted on.

Axis legend: S steps of a chunk, G selection groups.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from tqdm.auto import tqdm

from helijax.configs import OptimizerConfig
from helijax.errors import HelijaxError
from helijax.training import optim

VAL_BLOWUP = 10.0  # validation score / the untrained start's score above which a run has blown up
LOSS_BLOWUP = 100.0  # chunk loss / the lowest chunk loss so far above which a chunk counts as blown up
BLOWUP_CHUNKS = 3  # consecutive blown-up chunks that stop a run


@struct.dataclass
class TrainState:
    """Everything a step changes: the step count, the trainable parameters and the optimiser state."""

    step: jnp.ndarray  # int32 scalar
    params: Any
    opt_state: Any


@dataclasses.dataclass(frozen=True)
class Schedule:
    """How the loop runs one trainer (all counts in optimiser steps)."""

    name: str  # progress-bar label
    steps: int
    chunk: int  # steps per jitted scan call
    eval_every: int  # validation every so many steps (and at the end)
    checkpoint_every: int  # a checkpoint every so many steps (and at the end)
    max_to_keep: int = 2
    groups: int = 1  # G; > 1: the best is chosen per leading-axis slice of every parameter
    select_best: bool = True  # False: the final parameters, whatever validation says
    patience: int | None = None  # early stopping: stop after this many validations without a new best
    # stop after the chunk that passes this many training seconds, counted from the run's original start (a
    # resumed run continues the clock of its history); only the opt-in wall-clock budget sets one
    deadline_s: float | None = None
    stop_step: int | None = None  # stop as at a deadline after the chunk that reaches this step (a replayed one)
    retries: int = 0  # blow-ups the run backs off from (rewound, ``trainer.backed_off()``) before it fails
    advice: str = "Lower its learning rate."  # what a blow-up's error tells the user to do

    def validate(self) -> "Schedule":
        for field in ("steps", "chunk", "eval_every", "checkpoint_every"):
            if getattr(self, field) < 1:
                raise HelijaxError(f"{self.name}: {field} must be a positive integer (got {getattr(self, field)})")
        for field in ("eval_every", "checkpoint_every"):
            if getattr(self, field) % self.chunk:
                raise HelijaxError(f"{self.name}: {field} ({getattr(self, field)}) must be a multiple of the "
                                   f"chunk ({self.chunk})")
        return self


def apply_gradients(state: TrainState, grads, optimizer: OptimizerConfig) -> TrainState:
    """One optimiser update of ``state.params`` by ``grads`` (the one place every trainer's step ends)."""
    updates, opt_state = optim.make(optimizer).update(grads, state.opt_state, state.params)
    return TrainState(step=state.step + 1, params=optax.apply_updates(state.params, updates), opt_state=opt_state)


def init_state(params, optimizer: OptimizerConfig) -> TrainState:
    """Step 0 of a run from initial trainable ``params``."""
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=optim.make(optimizer).init(params))


class TrainingDiverged(HelijaxError):
    """A non-finite loss or parameter; ``state`` is the last finite state (also checkpointed)."""

    def __init__(self, message, state):
        super().__init__(message)
        self.state = state


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns: final and best-on-validation parameters and the history."""

    state: TrainState  # the state after the last step
    best_params: Any  # per group, the parameters at its best validation score
    best_score: np.ndarray  # [G] their validation scores (NaN without a validation split)
    best_step: np.ndarray  # [G] the step at which each was reached
    history: list  # dicts: step, the trainer's summary, val [G] where validated, elapsed_s
    resumed_from: int | None  # the checkpoint step a resumed run started from


@dataclasses.dataclass
class FitReport:
    """Side information of a fit: the recipe that ran, validation per group and the training history."""

    config: object
    best_val: list
    best_step: list
    history: list
    resumed_from: int | None
    choice: dict | None = None  # what was chosen on validation before or instead of training (relu-net)
    setup_s: float | None = None  # wall seconds from the call to the first training step (base, init, ridge)


@dataclasses.dataclass
class _Best:
    params: Any
    score: np.ndarray
    step: np.ndarray

    def update(self, params, score_G: np.ndarray, step: int, groups: int) -> bool:
        """Keep, group by group, the parameters with the lowest score (each group is its own problem).

        Returns whether any group improved.
        """
        better_G = score_G < self.score
        if groups > 1:
            pick = jnp.asarray(better_G)
            self.params = jax.tree.map(
                lambda new, old: jnp.where(pick.reshape((-1,) + (1,) * (new.ndim - 1)), new, old), params, self.params)
        elif better_G[0]:
            self.params = params
        self.score = np.where(better_G, score_G, self.score)
        self.step = np.where(better_G, step, self.step)
        return bool(np.any(better_G))


def _payload(state: TrainState, best: _Best) -> dict:
    return {"state": {"step": state.step, "params": state.params, "opt_state": state.opt_state},
            "best": {"params": best.params, "score": jnp.asarray(best.score, jnp.float32),
                     "step": jnp.asarray(best.step, jnp.int32)}}


def _unpack(tree) -> tuple[TrainState, _Best]:
    s, b = tree["state"], tree["best"]
    state = TrainState(step=s["step"], params=s["params"], opt_state=s["opt_state"])
    best = _Best(params=b["params"], score=np.asarray(b["score"], np.float64), step=np.asarray(b["step"], np.int64))
    return state, best


def train(trainer, state: TrainState, run_key, *, checkpoints=None, progress: bool = True,
          on_chunk: Callable[[int], None] | None = None) -> TrainResult:
    """Run ``trainer.schedule.steps`` steps from ``state`` (see the module docstring).

    ``checkpoints`` (a :class:`~helijax.training.checkpoints.Checkpoints`) that
    already hold a step are resumed from. ``on_chunk(step)`` is called after each
    chunk (tests use it to interrupt a run). With ``schedule.retries`` a blow-up
    rewinds the run to its last validated or checkpointed state and continues it
    with ``trainer.backed_off()`` (a history entry ``{"step", "backoff"}`` records
    it, so a resumed run backs off the same way).
    """
    sch = trainer.schedule.validate()
    has_val = trainer.has_validation
    best = _Best(state.params, np.full(sch.groups, np.inf), np.zeros(sch.groups, np.int64))
    history, resumed_from = [], None
    if checkpoints is not None and checkpoints.latest_step() is not None:
        resumed_from, tree, history = checkpoints.restore(_payload(state, best))
        state, best = _unpack(tree)
        state = trainer.place(state) if hasattr(trainer, "place") else state
    elif has_val:
        score = trainer.val_score(state.params)
        if sch.select_best:
            best.update(state.params, score, int(state.step), sch.groups)
        history.append({"step": int(state.step), "val": score.tolist(), "elapsed_s": 0.0})
    backoffs = sum(1 for h in history if "backoff" in h)
    for _ in range(backoffs):  # a resumed run continues at the rate its history backed off to
        trainer = trainer.backed_off()
    watch = _BlowUp(sch.name, history, _advice(sch, backoffs))
    stale = _stale(history, best)
    stopped = bool(history) and bool(history[-1].get("stopped_early"))
    good = state  # what a blow-up rewinds to: the last validated or checkpointed state
    bar = _progress_bar(progress, sch.name, sch.steps, int(state.step))
    started = time.perf_counter() - max((h.get("elapsed_s", 0.0) for h in history), default=0.0)
    try:
        while int(state.step) < sch.steps and not stopped:
            length = min(sch.chunk, sch.steps - int(state.step))
            try:
                new_state, metrics = trainer.advance(state, run_key, length)
                _guard(new_state, metrics, state, checkpoints if backoffs >= sch.retries else None, best, history,
                       sch.name, watch.advice)
                step = int(new_state.step)
                entry = {"step": step, **trainer.summary(metrics), "loss": float(np.mean(np.asarray(metrics["loss"]))),
                         "elapsed_s": time.perf_counter() - started}
                watch.loss(entry["loss"], step, new_state)
                late = step < sch.steps and ((sch.deadline_s is not None and entry["elapsed_s"] >= sch.deadline_s)
                                             or (sch.stop_step is not None and step >= sch.stop_step))
                validated = has_val and (step % sch.eval_every == 0 or step == sch.steps or late)
                if validated:
                    score = trainer.val_score(new_state.params)
                    entry["val"] = score.tolist()
                    watch.validation(score, step, new_state)
            except TrainingDiverged as err:
                if backoffs >= sch.retries:
                    raise
                backoffs += 1
                trainer, state = trainer.backed_off(), good
                history = [h for h in history if h["step"] <= int(good.step)]
                history.append({"step": int(good.step), "backoff": {"learning_rate": trainer.learning_rate,
                                                                    "reason": str(err)}})
                stale = _stale(history, best)
                watch.rewind(_advice(sch, backoffs))
                _rewind_bar(bar, int(good.step))
                continue
            state = new_state
            if validated and sch.select_best:
                stale = 0 if best.update(state.params, score, step, sch.groups) else stale + 1
            stop = sch.patience is not None and stale >= sch.patience
            if stop:
                entry["stopped_early"] = True
            elif late:  # out of wall time (or at a replayed deadline's step): the last chunk was validated above
                stop = entry["stopped_at_deadline"] = True
            history.append(entry)
            saved = checkpoints is not None and (step % sch.checkpoint_every == 0 or step == sch.steps or stop)
            if saved:
                checkpoints.save(step, _payload(state, best), history)
            if validated or saved:
                good = state
            _tick(bar, length, entry)
            if on_chunk is not None:
                on_chunk(step)
            if stop:
                break
    finally:
        if bar is not None:
            bar.close()
        if checkpoints is not None:
            checkpoints.wait()
    if not has_val or not sch.select_best:
        score = np.full(sch.groups, np.nan) if not has_val else np.asarray(history[-1].get("val", np.nan))
        best = _Best(state.params, np.broadcast_to(score, (sch.groups,)).astype(np.float64),
                     np.full(sch.groups, int(state.step)))
    return TrainResult(state, best.params, best.score, best.step, history, resumed_from)


def _stale(history: list, best: _Best) -> int:
    """Validations since the last new best (early stopping), from the history (a resumed or rewound run)."""
    return sum(1 for h in history if "val" in h and h["step"] > int(np.max(best.step)))


def _advice(sch: Schedule, backoffs: int) -> str:
    if not backoffs:
        return sch.advice
    return f"{sch.advice} (The run had already backed off its learning rate {backoffs} times.)"


def _rewind_bar(bar, step: int) -> None:
    if bar is not None:
        bar.n = step
        bar.refresh()


class _BlowUp:
    """Stops a run whose loss or validation score explodes while staying finite (see the module docstring)."""

    def __init__(self, name: str, history: list, advice: str):
        self.name, self.advice = name, advice
        start = [h for h in history if h.get("step") == 0 and "val" in h]
        self.start = np.asarray(start[0]["val"], np.float64) if start else None
        losses = [h["loss"] for h in history if "loss" in h]
        self.lowest = min(losses) if losses else np.inf
        self.run = 0

    def rewind(self, advice: str) -> None:
        """After a back-off: no blown-up chunks counted, the new advice."""
        self.run, self.advice = 0, advice

    def loss(self, loss: float, step: int, state) -> None:
        self.run = self.run + 1 if loss > LOSS_BLOWUP * self.lowest else 0
        self.lowest = min(self.lowest, loss)
        if self.run >= BLOWUP_CHUNKS:
            raise TrainingDiverged(
                f"{self.name}: training blew up: the loss has stayed above {LOSS_BLOWUP:g} times its lowest value "
                f"({self.lowest:.4g}) for {self.run} chunks, now {loss:.4g} at step {step}. {self.advice}", state)

    def validation(self, score_G, step: int, state) -> None:
        if self.start is None:
            return
        ratio_G = np.asarray(score_G) / np.maximum(self.start, 1e-30)
        worst = int(np.argmax(ratio_G))
        if ratio_G[worst] > VAL_BLOWUP:
            raise TrainingDiverged(
                f"{self.name}: training blew up: validation score {float(score_G[worst]):.4g} at step {step} is "
                f"{ratio_G[worst]:.3g} times that of the untrained start ({float(self.start[worst]):.4g}"
                f"{f', group {worst}' if len(ratio_G) > 1 else ''}). {self.advice}", state)


def _finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree.leaves(tree)
               if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating))


def _guard(new_state, metrics, last_good, checkpoints, best, history, name: str, advice: str) -> None:
    """Stop on a non-finite loss or parameter, keeping (and, given ``checkpoints``, checkpointing) the last finite
    state."""
    loss = np.asarray(metrics["loss"])
    if np.all(np.isfinite(loss)) and _finite(new_state.params):
        return
    rows = np.isfinite(loss).reshape(loss.shape[0], -1).all(axis=1)
    first_bad = int(last_good.step) + (int(np.argmax(~rows)) + 1 if not rows.all() else loss.shape[0])
    kept = checkpoints is not None and int(last_good.step) > 0  # the untrained start is not worth a checkpoint
    if kept:
        checkpoints.save(int(last_good.step), _payload(last_good, best), history)
    raise TrainingDiverged(
        f"{name}: training diverged: non-finite loss or parameters by step {first_bad}; kept the last finite "
        f"state (step {int(last_good.step)}){' in the checkpoint' if kept else ''}. {advice}", last_good)


def _progress_bar(progress: bool, name: str, total: int, initial: int):
    if not progress:
        return None
    return tqdm(total=total, initial=initial, desc=name, unit="step", dynamic_ncols=True)


def _tick(bar, length: int, entry: dict) -> None:
    if bar is None:
        return
    post = {k: f"{np.mean(entry[k]):.4g}" for k in ("train_rms", "train_loss", "val") if k in entry}
    bar.set_postfix(post, refresh=False)
    bar.update(length)
