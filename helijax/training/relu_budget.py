"""relu-net within a wall-clock budget: N, the output weight decay and the steps chosen on validation.

``fit relu-net --budget-s S`` (and the ``fast`` recipe, whose default it is) plans
the run after the closed-form base, so that the whole fit takes about S seconds:

0. **The step's arithmetic.** The recipe's bf16 matmuls pay off only on a CPU
   with bf16 matmul units; elsewhere (an AVX2-only machine) they run slower
   than fp32. At the smallest n the step is timed in both, and fp32 replaces
   bf16 where it is at least ``1 − DTYPE_MARGIN`` faster (:func:`faster_dtype`).
1. **What the budget affords.** One timed trial at the smallest n of the grid
   (``UNIT_FRACTIONS`` × N) gives a step's time; a step costs at most ∝ n, so
   scaling it is a conservative estimate for the larger n. The n that can still
   run ``recipe.budget_min_fraction`` of ``recipe.steps`` in what is left are
   affordable (the smallest n when none is).
2. **N and weight decay, in closed form, on validation.** The exemplar layer is
   drawn at N; its first n units are an exemplar layer of n units (the units are
   independent draws), so one set of ridge normal equations (:mod:`.relu_ridge`)
   on the largest affordable n scores every affordable n and every λ of
   ``recipe.ridge_lambdas`` on the validation subsample. Per head the best λ is
   kept; the n with the lowest overall validation RMS (f units, the paper's
   overall) is chosen, so a smaller n or a larger λ wins where the data over-fits.
3. **Steps.** A timed trial at that n gives the steps that fit in what is left
   (the cosine schedule is fitted to that length), at most ``recipe.steps`` and at
   most ``recipe.max_epochs`` passes over the training windows (:func:`step_cap`:
   a small data set gets the schedule it needs, not the whole budget).
4. **Training** starts from the chosen ridge output layer (``output_init``; its
   λ · mean unit power stays on as an L2 penalty on w, the ridge's objective),
   validates on the fixed subsample every ``eval_every`` steps, stops early after
   ``patience`` checks without a new best, and stops at the plan's deadline.

Timing makes the step count and dtype depend on the machine: the plan (n, λ,
steps, dtype, the ridge table, the step times) is returned, saved in ``model.json`` and beside the
checkpoints, and a resumed run replays it.

Axis legend: K unit counts, L λ values, H heads, N units.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import numpy as np

from helijax import outputs
from helijax.configs import ReluRecipe
from helijax.training import relu_ridge

UNIT_FRACTIONS = (1.0, 0.4, 0.2)  # n tried, as fractions of recipe.hidden_units (largest first)
DTYPE_MARGIN = 0.9  # fp32 replaces the recipe's bf16 where its step takes at most this fraction of bf16's
TIMED_STEPS = 50  # steps of the one timed trial call (compiled ahead of time, thrown away)
FINAL_CHECK_FACTOR = 3.5  # the final fp32 check on the whole split costs about this × one subsample check per window


@dataclasses.dataclass(frozen=True)
class Plan:
    """What the budget chose, and why (every number recorded in ``model.json``)."""

    hidden_units: int
    steps: int
    lam: tuple  # [H] ridge λ per head (relative, see relu_ridge)
    l2: tuple  # [H] the penalty on |w|² in training: λ · mean unit power of the chosen layer
    unit_counts: tuple  # the grid of n
    ridge_counts: tuple  # the n the budget affords, scored in closed form (largest first)
    ridge_val_rms: list  # [K, L, H] validation RMS (f units) of every (n, λ) ridge output layer
    ridge_overall: list  # [K] overall validation RMS of each n at its per-head best λ
    step_ms: dict  # {n: measured ms per step, validation share included} of the n timed
    matmul_dtype: str  # the step's matmul operands: the recipe's, or float32 where that was faster
    dtype_step_ms: dict  # {dtype: ms per step at the smallest n} of the dtypes timed ({} when only one ran)
    planned_s: float  # seconds left for training when the plan was made (training stops there)
    planned_at_s: float  # seconds into the fit when the plan was made

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def faster_dtype(step_s_by_dtype: dict, preferred: str) -> str:
    """``preferred``, unless float32's timed step takes at most ``DTYPE_MARGIN`` of its time."""
    fp32 = step_s_by_dtype.get("float32")
    if preferred == "float32" or fp32 is None or fp32 > DTYPE_MARGIN * step_s_by_dtype[preferred]:
        return preferred
    return "float32"


def unit_grid(num_units: int) -> tuple[int, ...]:
    """The n tried: ``UNIT_FRACTIONS`` of N, distinct, largest first, at least 1."""
    return tuple(sorted({max(1, int(round(f * num_units))) for f in UNIT_FRACTIONS}, reverse=True))


def choose_capacity(heads, data, val, recipe: ReluRecipe, key, target_std_H, counts=None):
    """``-> (k, pick_H, table)``: the index in ``counts`` (default :func:`unit_grid`) of the n with the lowest
    overall validation RMS, each head's λ index there, and the ridge table (``heads`` hold the largest n)."""
    counts = unit_grid(recipe.hidden_units) if counts is None else tuple(counts)
    rows = relu_ridge.subsample(data.index.shape[0], recipe.ridge_rows, key)
    val_rows = np.arange(val.index.shape[0])
    table = relu_ridge.nested_fit(heads, data, val, counts, recipe.ridge_lambdas, rows, val_rows,
                                  recipe.matmul_dtype)
    rms_KxLxH = table["val_rms"] * np.asarray(target_std_H)
    # a λ too small for float32 can fail to factorise (NaN): such a candidate is never chosen
    rms_KxLxH = np.where(np.isfinite(rms_KxLxH), rms_KxLxH, np.inf)
    pick_KxH = np.argmin(rms_KxLxH, axis=1)
    best_KxH = np.take_along_axis(rms_KxLxH, pick_KxH[:, None], axis=1)[:, 0]
    overall_K = np.sqrt(np.mean(best_KxH**2, axis=-1))
    k = int(np.argmin(overall_K))
    table.update(counts=counts, rms_f=rms_KxLxH, overall=overall_K, pick=pick_KxH)
    return k, pick_KxH[k], table


def affordable(counts, trial, left_s, recipe: ReluRecipe) -> tuple[int, ...]:
    """The n of ``counts`` (largest first) that can run ``budget_min_fraction`` of the steps in ``left_s()``.

    ``trial(n)`` times a step at n. From the smallest n up, the next n is timed only
    while it may fit: a step at a larger n is no cheaper than at a smaller one, and
    once two n are timed a step's cost is extrapolated as fixed + per-unit (if that
    misses the need by a fifth, the larger n are not tried). At least the smallest n.
    """
    need = recipe.budget_min_fraction * recipe.steps
    fits = lambda step_s: steps_within(left_s(), step_s, recipe) >= need  # noqa: E731
    up = sorted(counts)
    timed = [(up[0], trial(up[0]))]
    best = up[0]
    for n in up[1:]:
        (n0, t0), (n1, t1) = timed[0] if len(timed) == 1 else timed[-2], timed[-1]
        if not fits(t1):
            break
        if len(timed) > 1 and steps_within(left_s(), t1 + (t1 - t0) * (n - n1) / (n1 - n0), recipe) < 0.8 * need:
            break
        timed.append((n, trial(n)))
        if not fits(timed[-1][1]):
            break
        best = n
    return tuple(c for c in counts if c <= best)


def truncate(heads, n: int):
    """The first ``n`` hidden units of every head."""
    return {"W": heads["W"][:, :, :n], "B": heads["B"][:, :n], "w": heads["w"][:, :n], "b": heads["b"]}


def time_step(step_fn, repeats: int = 2) -> float:
    """Seconds of the last of ``repeats`` calls of ``step_fn()`` (the first compiles)."""
    seconds = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(step_fn())
        seconds = time.perf_counter() - t0
    return seconds


def step_cap(recipe: ReluRecipe, num_examples: int) -> int:
    """``recipe.steps``, or fewer where ``recipe.max_epochs`` passes over ``num_examples`` windows take fewer
    (whole chunks, at least one): a small data set gets a schedule as long as it needs, not the budget's."""
    if recipe.max_epochs is None:
        return recipe.steps
    steps = int(recipe.max_epochs * num_examples / recipe.batch_size) // recipe.chunk * recipe.chunk
    return int(min(recipe.steps, max(recipe.chunk, steps)))


def steps_within(seconds: float, step_s: float, recipe: ReluRecipe) -> int:
    """Whole chunks of steps that fit in ``seconds``, at most ``recipe.steps``, at least one chunk."""
    steps = int(seconds / max(step_s, 1e-9)) // recipe.chunk * recipe.chunk
    return int(min(recipe.steps, max(recipe.chunk, steps)))


def planned_recipe(recipe: ReluRecipe, hidden_units: int, steps: int) -> ReluRecipe:
    """The recipe the budget runs: its N and steps, warm-up and checks scaled to the run, no budget left to plan."""
    every = max(recipe.chunk, min(recipe.eval_every, steps // 4) // recipe.chunk * recipe.chunk)
    return dataclasses.replace(recipe, hidden_units=hidden_units, steps=steps,
                               warmup_steps=min(recipe.warmup_steps, steps // 10), eval_every=every,
                               checkpoint_every=every, budget_s=None)


PLAN_JSON = "budget-plan.json"  # beside a run's checkpoints: the plan a resumed run replays


def load_plan(checkpoints) -> dict | None:
    """The plan saved with ``checkpoints`` by the run being resumed (None: a new run or no checkpoints)."""
    if checkpoints is None or checkpoints.latest_step() is None:
        return None
    path = os.path.join(checkpoints.directory, PLAN_JSON)
    if not os.path.isfile(path):
        return None
    with open(path) as fh:
        return json.load(fh)


def save_plan(checkpoints, plan: Plan) -> None:
    """Write ``plan`` beside the checkpoints (atomically), so that ``--resume`` trains the same run."""
    if checkpoints is None:
        return
    outputs.write_text_atomic(os.path.join(checkpoints.directory, PLAN_JSON), json.dumps(plan.as_dict(), indent=1))
