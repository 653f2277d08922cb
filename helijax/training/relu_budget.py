"""relu-net's plan: N, the output weight decay and the steps, chosen on validation within a budget.

The ``fast`` recipe plans its run after the closed-form base, within a budget of
**work** (``recipe.work_budget``, example-unit gradients per head: steps × batch
× N). The plan reads no clock, so the same data, recipe and seed give the same
plan on every machine, and bit-identical parameters on the same machine and
software. ``fit relu-net --budget-s S`` asks for a **wall-clock** budget instead
(opt-in; the plan then depends on the machine and its load):

1. **What the budget affords.** At each n of the grid (``UNIT_FRACTIONS`` × N) the
   budget buys a number of steps: work / (batch · n), or, on the clock, the
   steps whose timed cost fits in what is left (a trial at the smallest n first;
   a step costs at most ∝ n). The n that can still run
   ``recipe.budget_min_fraction`` of ``recipe.steps`` are affordable (the
   smallest n when none is).
2. **N and weight decay, in closed form, on validation.** The exemplar layer is
   drawn at N; its first n units are an exemplar layer of n units (the units are
   independent draws), so one set of ridge normal equations (:mod:`.relu_ridge`)
   on the largest affordable n scores every affordable n and every λ of
   ``recipe.ridge_lambdas`` on the validation subsample. Per head the best λ is
   kept; the n with the lowest overall validation RMS (f units, the paper's
   overall) is chosen, so a smaller n or a larger λ wins where the data over-fits.
3. **Steps.** What the budget buys at that n, at most ``recipe.steps`` and at most
   ``recipe.max_epochs`` passes over the training windows (:func:`step_cap`: a
   small data set gets the schedule it needs, not the whole budget); the cosine
   schedule is fitted to that length.
4. **Training** starts from the chosen ridge output layer (``output_init``; its
   λ · mean unit power stays on as an L2 penalty on w, the ridge's objective),
   validates on the fixed subsample every ``eval_every`` steps and stops early
   after ``patience`` checks without a new best; a wall-clock plan also stops at
   its deadline, counted in training seconds from the run's original start.

The matmul dtype is the recipe's setting, never a timing. The plan (n, λ, steps,
the ridge table; on the clock also the step times, the deadline and the step it
stopped at) is returned, saved in ``model.json`` and beside the checkpoints: a
resumed run replays it, and so does ``fit --plan RUN/model.json`` on a fresh fit
(a replayed deadline stops at the recorded step, not on the clock).

Axis legend: K unit counts, L λ values, H heads, N units.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from helijax import outputs
from helijax.configs import ReluRecipe
from helijax.errors import HelijaxError
from helijax.models import relu
from helijax.training import relu_ridge, relu_step

UNIT_FRACTIONS = (1.0, 0.4, 0.2)  # n tried, as fractions of recipe.hidden_units (largest first)
TIMED_STEPS = 50  # wall-clock plans: steps of the one timed trial call (compiled ahead of time, thrown away)
FINAL_CHECK_FACTOR = 3.5  # the final fp32 check on the whole split costs about this × one subsample check per window
EXTRAPOLATION_SLACK = 0.8  # wall-clock plans: an n whose extrapolated steps miss the need by more is not timed


@dataclasses.dataclass(frozen=True)
class Plan:
    """What the budget chose, and why (every number recorded in ``model.json``)."""

    budget: str  # "work" (the recipe's work_budget) | "time" (the opt-in budget_s, on the clock)
    hidden_units: int
    steps: int
    lam: tuple  # [H] ridge λ per head (relative, see relu_ridge)
    l2: tuple  # [H] the penalty on |w|² in training: λ · mean unit power of the chosen layer
    unit_counts: tuple  # the grid of n
    ridge_counts: tuple  # the n the budget affords, scored in closed form (largest first)
    ridge_val_rms: list  # [K, L, H] validation RMS (f units) of every (n, λ) ridge output layer
    ridge_overall: list  # [K] overall validation RMS of each n at its per-head best λ
    matmul_dtype: str  # the step's matmul operands: the recipe's setting (float32 where the backend has no bf16)
    work: float  # example-unit gradients per head the planned steps cost: steps × batch × n
    step_ms: dict  # time plans: {n: measured ms per step, validation share included} of the n timed ({}: work)
    planned_s: float | None  # time plans: seconds left for training when the plan was made
    planned_at_s: float | None  # time plans: seconds into the fit when the plan was made
    deadline_s: float | None  # time plans: training stops after this many training seconds (None: work plans)

    def as_dict(self) -> dict:
        """As JSON has it (lists, string keys): a fresh plan equals the same plan read back from a file."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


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


def affordable(counts, steps_at, recipe: ReluRecipe) -> tuple[int, ...]:
    """The n of ``counts`` (largest first) that can run ``budget_min_fraction`` of ``recipe.steps``.

    ``steps_at(n)`` is what the budget buys at n. From the smallest n up, the next
    n is asked only while the last one fits: a larger n never buys more steps. At
    least the smallest n.
    """
    need = recipe.budget_min_fraction * recipe.steps
    up = sorted(counts)
    best = up[0]
    for n in up[1:]:
        if steps_at(best) < need or steps_at(n) < need:
            break
        best = n
    return tuple(c for c in counts if c <= best)


def steps_for_work(work: float, n: int, recipe: ReluRecipe) -> int:
    """Whole chunks of steps that ``work`` example-unit gradients buy at n units, at most ``recipe.steps``,
    at least one chunk."""
    return _whole_chunks(work / (recipe.batch_size * n), recipe)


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
    return _whole_chunks(recipe.max_epochs * num_examples / recipe.batch_size, recipe)


def steps_within(seconds: float, step_s: float, recipe: ReluRecipe) -> int:
    """Whole chunks of steps that fit in ``seconds``, at most ``recipe.steps``, at least one chunk."""
    return _whole_chunks(seconds / max(step_s, 1e-9), recipe)


def _whole_chunks(steps: float, recipe: ReluRecipe) -> int:
    return int(min(recipe.steps, max(recipe.chunk, int(steps) // recipe.chunk * recipe.chunk)))


def planned_recipe(recipe: ReluRecipe, hidden_units: int, steps: int) -> ReluRecipe:
    """The recipe the budget runs: its N and steps, warm-up and checks scaled to the run, no budget left to plan."""
    every = max(recipe.chunk, min(recipe.eval_every, steps // 4) // recipe.chunk * recipe.chunk)
    return dataclasses.replace(recipe, hidden_units=hidden_units, steps=steps,
                               warmup_steps=min(recipe.warmup_steps, steps // 10), eval_every=every,
                               checkpoint_every=every, budget_s=None, work_budget=None)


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


def save_plan(checkpoints, plan: dict) -> None:
    """Write ``plan`` beside the checkpoints (atomically), so that ``--resume`` trains the same run."""
    if checkpoints is None or plan is None:
        return
    outputs.write_text_atomic(os.path.join(checkpoints.directory, PLAN_JSON), json.dumps(plan, indent=1))


def plan_of_run(path: str) -> dict:
    """The plan a fitted relu-net run recorded (``RUN`` or ``RUN/model.json``), for ``fit --plan``."""
    file = os.path.join(path, "model.json") if os.path.isdir(path) else path
    try:
        with open(file) as fh:
            doc = json.load(fh)
    except (OSError, ValueError) as err:
        raise HelijaxError(f"{file}: cannot read a run's model.json ({err})") from None
    plan = ((doc.get("fit") or {}).get("choice") or {}).get("budget") if isinstance(doc, dict) else None
    if not isinstance(plan, dict) or "hidden_units" not in plan or "ridge_counts" not in plan:
        raise HelijaxError(f"{file}: records no relu-net plan (fit.choice.budget); only a planned relu-net fit "
                           "(the fast recipe, or --budget-s) can be replayed")
    return plan


# ----------------------------------------------------------------------------- the plan of one fit


def plan_budget(heads, data, val_train, val, recipe: ReluRecipe, key, run_key, started: float, checkpoints=None,
                mesh=None, replay: dict | None = None) -> dict:
    """The run this module plans within ``recipe.work_budget`` (or ``recipe.budget_s`` seconds from
    ``started``): ``-> {"recipe", "heads", "l2" [H] or None, "record"}``.

    A resumed run (``checkpoints`` holding a plan) and ``replay`` (a recorded plan)
    replay the saved N, steps and dtype; λ comes from the same ridge table.
    """
    recipe = dataclasses.replace(recipe, steps=step_cap(recipe, data.index.shape[0]))
    counts = unit_grid(recipe.hidden_units)
    saved = load_plan(checkpoints)
    if saved is None and replay is not None:
        saved = dict(replay, replayed=True)
    clock = None
    if saved is not None:
        _check_replayable(saved, counts)
        recipe = dataclasses.replace(recipe, matmul_dtype=saved["matmul_dtype"])
        affordable_n = tuple(int(c) for c in saved["ridge_counts"])
        steps_at = lambda n: int(saved["steps"])  # noqa: E731
    elif recipe.budget_s is not None:
        clock = _Clock(heads, counts[-1], data, val_train, val, recipe, run_key, started, mesh)
        affordable_n = affordable(counts, clock.steps_at, recipe)
        steps_at = clock.steps_at
    else:
        steps_at = lambda n: steps_for_work(recipe.work_budget, n, recipe)  # noqa: E731
        affordable_n = affordable(counts, steps_at, recipe)
    n, table, pick_H = affordable_n[0] if saved is None else int(saved["hidden_units"]), None, None
    if val_train is not None:  # validation's choice among the affordable n (the data may want fewer units)
        k, _, table = choose_capacity(truncate(heads, affordable_n[0]), data, val_train,
                                      dataclasses.replace(recipe, hidden_units=affordable_n[0]), key,
                                      data.target_std_H, counts=affordable_n)
        n = affordable_n[k] if saved is None else n
        pick_H = table["pick"][affordable_n.index(n)] if saved is None else _recorded_pick(saved, recipe)
    steps = steps_at(n)
    heads, l2_H, lam_H = _planned_heads(truncate(heads, n), table, affordable_n, n, pick_H, recipe)
    if saved is not None:
        record = saved
    else:
        record = Plan(
            budget="work" if clock is None else "time", hidden_units=int(n), steps=int(steps),
            lam=tuple(float(v) for v in lam_H),
            l2=tuple(float(v) for v in (np.zeros(relu.NUM_HEADS) if l2_H is None else np.asarray(l2_H))),
            unit_counts=tuple(int(c) for c in counts), ridge_counts=tuple(int(c) for c in affordable_n),
            ridge_val_rms=[] if table is None else np.asarray(table["rms_f"]).tolist(),
            ridge_overall=[] if table is None else np.asarray(table["overall"]).tolist(),
            matmul_dtype=recipe.matmul_dtype, work=float(steps * recipe.batch_size * n),
            step_ms={} if clock is None else clock.step_ms(),
            planned_s=None if clock is None else float(clock.left_s()),
            planned_at_s=None if clock is None else float(time.perf_counter() - started),
            deadline_s=None).as_dict()
    return {"recipe": planned_recipe(recipe, n, steps), "heads": heads, "l2": l2_H, "record": record}


def _recorded_pick(saved: dict, recipe: ReluRecipe) -> np.ndarray:
    """``[H]`` index into ``recipe.ridge_lambdas`` of each head's recorded λ (a replay keeps the plan's λ)."""
    grid = [float(v) for v in recipe.ridge_lambdas]
    missing = [v for v in saved["lam"] if float(v) not in grid]
    if missing:
        raise HelijaxError(f"the recorded plan's ridge λ {missing} are not in this recipe's grid {grid}")
    return np.asarray([grid.index(float(v)) for v in saved["lam"]])


def _check_replayable(saved: dict, counts: tuple) -> None:
    if tuple(saved.get("unit_counts", ())) != counts:
        raise HelijaxError(f"the recorded plan chose among N = {list(saved.get('unit_counts', []))}, this recipe's "
                           f"grid is {list(counts)}: replay it with the --hidden-units it was planned with")


class _Clock:
    """The opt-in wall-clock budget's costs: the steps that fit at n, from timed trials (each n timed once)."""

    def __init__(self, heads, smallest: int, data, val_train, val, recipe: ReluRecipe, run_key, started, mesh=None):
        self.heads, self.data, self.val_train, self.recipe = heads, data, val_train, recipe
        self.run_key, self.started, self.mesh = run_key, started, mesh
        self.timing = {}
        self._time(smallest)
        self.final_s = _final_check_s(self.timing[smallest][1], val_train, val)

    def _time(self, n: int) -> None:
        if n not in self.timing:
            self.timing[n] = _timed_trial(self.heads, n, self.data, self.val_train, self.recipe, self.run_key,
                                          self.mesh)

    def per_step_s(self, n: int) -> float:
        """Seconds per step at n, its share of the validation checks included."""
        step_s, check_s = self.timing[n]
        return step_s + check_s / min(self.recipe.eval_every, self.recipe.steps)

    def left_s(self) -> float:
        return self.recipe.budget_s - (time.perf_counter() - self.started) - self.final_s

    def steps_at(self, n: int) -> int:
        """The steps that fit at n in what is left; an n whose cost, extrapolated as fixed + per unit from the
        two largest n timed, misses the need by more than ``EXTRAPOLATION_SLACK`` is not timed (0)."""
        if n not in self.timing:
            below = sorted(self.timing)[-2:]
            if len(below) == 2:
                (n0, n1), (t0, t1) = below, [self.per_step_s(c) for c in below]
                guess = t1 + (t1 - t0) * (n - n1) / (n1 - n0)
                need = self.recipe.budget_min_fraction * self.recipe.steps
                if steps_within(self.left_s(), guess, self.recipe) < EXTRAPOLATION_SLACK * need:
                    return 0
            self._time(n)
        return steps_within(self.left_s(), self.per_step_s(n), self.recipe)

    def step_ms(self) -> dict:
        return {int(n): 1e3 * self.per_step_s(n) for n in self.timing}


def _final_check_s(check_s: float, val_train, val) -> float:
    """The final fp32 check on the whole validation split, from the time of one check on the subsample."""
    if val_train is None:
        return 0.0
    return check_s * FINAL_CHECK_FACTOR * val.index.shape[0] / val_train.index.shape[0]


def _planned_heads(heads, table, counts, n: int, pick_H, recipe: ReluRecipe):
    """``-> (heads, l2 [H] or None, λ [H])``: the n-unit layer with its ridge output layer (``output_init``) and
    the ridge's penalty λ · mean unit power, per head; without validation: as drawn, no penalty."""
    if table is None:
        return heads, None, np.full(relu.NUM_HEADS, min(recipe.ridge_lambdas))
    k = counts.index(n)
    lam_H = np.asarray(recipe.ridge_lambdas, float)[pick_H]
    l2_H = jnp.asarray(lam_H * table["power"][:, :n].mean(axis=1), jnp.float32)
    if recipe.output_init == "ridge":
        wb_HxM = table["wb"][k][pick_H, np.arange(relu.NUM_HEADS)]
        ok_H = jnp.all(jnp.isfinite(wb_HxM), axis=-1)  # a head no λ could solve starts at η = 0
        wb_HxM = jnp.where(ok_H[:, None], wb_HxM, 0.0)
        heads = dict(heads, w=wb_HxM[:, :n], b=wb_HxM[:, -1])
    return heads, l2_H, lam_H


def _timed_trial(heads, n: int, data, val_train, recipe: ReluRecipe, run_key, mesh=None):
    """``-> (seconds per step, seconds per validation check)`` at n, timed on thrown-away calls (drawing the
    minibatches included)."""
    trial = planned_recipe(recipe, n, recipe.steps)
    state = relu_step.init_state(truncate(heads, n), trial)
    step_s = _warm_step_s(state, data, trial, run_key, mesh)
    check_s = 0.0
    if val_train is not None:
        check_s = time_step(lambda: relu_step.residual_rms(state.params, val_train, matmul_dtype=trial.matmul_dtype))
    return step_s, check_s


def _warm_step_s(state, data, recipe: ReluRecipe, run_key, mesh=None) -> float:
    """Seconds per step of one call drawing and scanning ``TIMED_STEPS`` minibatches, both compiled ahead of
    time, so that the one call timed is warm and no steps run only to compile."""
    length = TIMED_STEPS
    draw = relu_step.draw_batches.lower(data, run_key, state.step, batch_size=recipe.batch_size, length=length,
                                        dtype=recipe.matmul_dtype).compile()
    scan = relu_step.scan_steps.lower(state, draw.out_info, recipe=recipe, mesh=mesh).compile()
    t0 = time.perf_counter()
    jax.block_until_ready(scan(state, draw(data, run_key, state.step)))
    return (time.perf_counter() - t0) / length

