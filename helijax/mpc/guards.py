"""Guards that keep an MPC controller where its model was fitted (issue 34): stick box, stick rate, clamped inputs.

A learned model is right where its data was. Gradient shooting finds the plan its
model scores best, and nothing stops that plan from lying where the model was
never fitted: a stick moved from −1 to 1 in one sample is a u̇ of 100/s at 50 Hz,
against a few per second in the pilot's data, and a model with terms in u̇ (Linear
Lag, Quadratic Lag and every model built on them) extrapolates those terms
linearly or quadratically. The guards, each from the training split of the
model's own data (:class:`DataRange`):

* ``sticks="data"``: each stick within its training range (∩ the stick box);
* ``stick_rate``: each stick's |u̇| at most its largest (or a quantile) on train;
* ``clamp_inputs``: every window feature (v, ω, u, u̇) clipped to its training
  range before the model reads it (the model's prediction saturates at the data's
  edge instead of extrapolating; the gradient there is zero).

They act in the controller alone (its plan's feasible set, its copy of the model),
so no one-step or free-run score changes; on data inside the training range the
clamp is the identity (a test checks it on the test split).

Axis legend: F features per row (7 + 2 C), C controls.
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from helijax import features
from helijax.configs import MpcGuard
from helijax.errors import HelijaxError
from helijax.fitted import Model
from helijax.mpc.controller import StickBounds


@dataclasses.dataclass(frozen=True)
class DataRange:
    """What a model's training split covers: each row feature's range and each stick's |u̇| bound."""

    lo_F: np.ndarray  # [F] smallest value of each feature of a row [v ω 1 u u̇]
    hi_F: np.ndarray  # [F] largest
    rate_C: np.ndarray  # [C] 1/s, |u̇| at the guard's quantile

    @property
    def num_controls(self) -> int:
        return int(self.rate_C.shape[0])


def data_range(train_split, guard: MpcGuard | None = None) -> DataRange:
    """:class:`DataRange` of a prepared training split (its valid samples; ``guard`` gives the rate quantile)."""
    guard = guard or MpcGuard()
    rows = np.asarray(train_split.xy, np.float64)[np.asarray(train_split.parts.valid_mask())]
    C = features.num_controls_of(rows.shape[-1])
    du = np.abs(rows[:, features.X_SIZE + C : features.X_SIZE + 2 * C])
    return DataRange(lo_F=rows.min(0), hi_F=rows.max(0), rate_C=np.quantile(du, guard.rate_quantile, axis=0))


def stick_bounds(rng: DataRange, guard: MpcGuard) -> StickBounds | None:
    """The plan's feasible set under ``guard`` (None: the plain stick box)."""
    if guard.sticks == "box" and not guard.stick_rate:
        return None
    C, X = rng.num_controls, features.X_SIZE
    lo, hi = -np.ones(C), np.ones(C)
    if guard.sticks == "data":
        lo, hi = np.maximum(lo, rng.lo_F[X : X + C]), np.minimum(hi, rng.hi_F[X : X + C])
    rate = jnp.asarray(rng.rate_C, jnp.float32) if guard.stick_rate else None
    return StickBounds(lo=jnp.asarray(lo, jnp.float32), hi=jnp.asarray(hi, jnp.float32), rate=rate)


def clamped_predict_window(inner, params, win_ExWxF):
    """``inner``'s f on windows whose every feature is clipped to ``params``' range ``[lo_F, hi_F]``."""
    return inner(params["model"], jnp.clip(win_ExWxF, params["lo_F"], params["hi_F"]))


def clamped(model: Model, rng: DataRange) -> Model:
    """``model`` reading its windows clipped to its training range (the same name, window and controls)."""
    params = {"model": model.params, "lo_F": jnp.asarray(rng.lo_F, jnp.float32),
              "hi_F": jnp.asarray(rng.hi_F, jnp.float32)}
    return dataclasses.replace(model, params=params,
                               predict_window=functools.partial(clamped_predict_window, model.predict_window))


def guarded(model: Model, rng: DataRange | None, guard: MpcGuard) -> tuple[Model, StickBounds | None]:
    """The controller's model and the plan's bounds under ``guard``: ``(model, bounds)``."""
    if not guard.any:
        return model, None
    if rng is None:
        raise HelijaxError(f"{model.name}: an MPC guard needs the model's training data (its range), which is "
                           "not here")
    return (clamped(model, rng) if guard.clamp_inputs else model), stick_bounds(rng, guard)
