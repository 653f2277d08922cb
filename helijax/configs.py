"""Every setting of helijax, with units, in one tree: ``configs.paper()`` and ``configs.tiny()``.

Section V of the paper reads top to bottom here: the protocol (50 Hz, H = 0.5 s,
the 318 / 152 / 159 split by part), the closed-form fits, the ReLU Network
Model's training recipe (Section V-B), the initialisation ablation (V-C), the
figures, and what helijax adds beyond the paper (relu-deep, multi-step
fine-tuning, rollouts, sweeps). ``paper()`` is the paper's study on the
simulator's ``paper`` preset; ``tiny()`` is the same study shrunk until it runs
in seconds on a CPU, for tests and CI. Every default is written once, here;
the library, the CLI and the experiment scripts read it.

Every class is a frozen dataclass: hashable (a static ``jit`` argument) and
changed with ``dataclasses.replace``. Each setting declares its domain beside
its default (``checked(default, DOMAIN)``, :mod:`helijax.config_domains`), and a
class the rules between its fields (``cross_checks``); ``validate()`` checks a
whole tree, which :func:`get` and ``--set`` do before any work. Simulator
physics lives with the simulator (``helijax.sim.params``, presets named here by
string).
"""

from __future__ import annotations

import dataclasses

from helijax import config_domains
from helijax.config_domains import (
    BOOL,
    NAME,
    NONNEGATIVE,
    NONNEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Domain,
    at_least,
    checked,
    divides_rate,
    increasing_pair,
    interval,
    list_of,
    one_of,
    optional,
    samples,
)
from helijax.errors import HelijaxError


class Checked:
    """A config whose every setting's domain is declared (:mod:`helijax.config_domains`): ``validate()`` checks
    the whole tree below it, durations as whole samples at ``rate_hz`` (default: its protocol's; a tree without
    one and no rate given: durations need only be positive)."""

    def validate(self, rate_hz: float | None = None):
        """``self``, or a :class:`~helijax.config_domains.ConfigError` with one line per setting out of domain."""
        if rate_hz is None:
            rate_hz = getattr(getattr(self, "protocol", None), "rate_hz", None)
        return config_domains.validate(self, rate_hz)


# ----------------------------------------------------------------------------- the protocol (Section V)


@dataclasses.dataclass(frozen=True)
class Protocol(Checked):
    """How a dataset becomes examples: model rate, history horizon, split by part."""

    rate_hz: float = checked(50.0, POSITIVE)  # Hz, model sample rate (Section V-D: "downsample to 50 Hz")
    # s, history horizon H of every lag model and of p_t (Section V-D)
    horizon_s: float = checked(0.5, samples(positive=False))
    # train / validation / test parts of 629 (Section V-A)
    split: tuple[int, int, int] = checked((318, 152, 159), list_of(NONNEGATIVE_INT, length=3))
    part_s: float = checked(10.0, POSITIVE)  # s, part length of imported and simulated data (Section V-A)

    def cross_checks(self, rate_hz):
        if self.split[0] < 1:
            yield "split", "must give the training split at least one part"
        if self.horizon_s >= self.part_s:
            yield "horizon_s", f"must be shorter than part_s ({self.part_s:g} s)"


PROTOCOL = Protocol()
PAPER_HIDDEN_UNITS = 2500  # N, hidden units per ReLU head (Section V-D)

# Names the settings choose among. Their tables live in the simulator and the model registry, which import this
# module, so the names are written here too (tests/test_config_domains.py holds each equal to its table).
SIM_AIRFRAMES = ("n9", "rmax", "450")  # helijax.sim.params.AIRFRAMES
SIM_PRESETS = ("tiny", "paper", "paper-4x", "tiny-exact", "paper-exact", "paper-4x-exact")  # sim.presets.PRESETS
MANEUVER_FAMILIES = (  # helijax.sim.maneuvers.NAMES
    "hover", "forward_sideways_flight", "vertical_sweeps", "inverted_vertical_sweeps", "stop_and_go",
    "flips", "rolls", "loops", "turns", "circles", "dodging", "orientation_sweeps",
    "orientation_sweeps_with_motion", "funnels", "freestyle_gentle", "tictocs", "chaos",
    "freestyle_aggressive", "free_fall",
)
MANEUVER_UNIFORMS = 32  # helijax.sim.maneuvers.NUM_PRM, uniform random numbers per part
MODEL_NAMES = ("linear-accel", "linear-lag", "quadratic-lag", "linear-lag-states", "relu-net", "relu-net-ms",
               "relu-deep", "mlp")  # helijax.models.MODEL_NAMES

# ----------------------------------------------------------------------------- closed-form models (Eq. 3-5)


@dataclasses.dataclass(frozen=True)
class LinearConfig(Checked):
    """Fit settings for the closed-form models (defaults reproduce the paper: plain least squares)."""

    # s, lag horizon H; None = the data's (Prepared.horizon_s); ≤ it
    horizon_s: float | None = checked(None, optional(samples(positive=False)))
    # Tikhonov weight on coefficients of unit-RMS columns (dimensionless). None: chosen per
    # component on the validation split from ridge_grid (plain least squares, 0, when there is
    # no validation split); a number: that weight for every component (0 = the paper's fit).
    ridge: float | None = checked(None, optional(NONNEGATIVE))
    ridge_grid: tuple[float, ...] = checked((0.0, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0), list_of(NONNEGATIVE))
    chunk_examples: int = checked(8192, POSITIVE_INT)  # examples per jitted design chunk (memory only, not results)
    max_cond: float = checked(1e10, POSITIVE)  # scaled XᵀX condition number above which Cholesky gives way to lstsq
    # lstsq cut-off on eigenvalues of scaled XᵀX (≈ 1e-5 on singular values of X)
    rcond: float = checked(1e-10, POSITIVE)


# ----------------------------------------------------------------------------- optimisers (one factory)


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """What :func:`helijax.training.optim.make` builds: an optax transformation and its schedule."""

    name: str  # "sgd" (heavy-ball momentum) | "adam" | "adamw"
    learning_rate: float  # peak step size
    # "halve": ×0.5 at decay_step | "warmup_cosine": linear warm-up, cosine to end | "cosine" | "constant"
    schedule: str
    steps: int  # length of the run (where cosine schedules end)
    decay_step: int = 0  # "halve": the step at which the rate halves
    warmup_steps: int = 0  # "warmup_cosine": linear warm-up steps from 0
    end_fraction: float = 0.0  # cosine schedules: final rate as a fraction of the peak
    momentum: float = 0.0  # "sgd": heavy-ball coefficient
    weight_decay: float = 0.0  # "adamw": decoupled decay per step × rate
    clip_norm: float | None = None  # global gradient-norm clip before the update (None: none)


# ----------------------------------------------------------------------------- the ReLU Network Model (V-B)

RELU_RECIPES = ("paper", "fast", "tiny")
MATMUL_DTYPES = ("float32", "bfloat16")
# Closed-form bases relu-net's residual may start from, chosen per component on validation ("auto").
BASE_CANDIDATES = ("quadratic-lag", "linear-lag", "linear-lag-states")
# "quadratic-lag": the paper's | "auto": per component, for the free run as well as one step ahead
# (helijax.models.base_choice) | "auto-one-step": per component, one step ahead alone (the ablation)
RELU_BASES = ("quadratic-lag", "auto", "auto-one-step")


@dataclasses.dataclass(frozen=True)
class BaseChoice(Checked):
    """How ``--base auto`` chooses relu-net's base per component (:mod:`helijax.models.base_choice`)."""

    # α: std of the i.i.d. noise on every v, ω entry of the window, as a fraction of that channel's std over the
    # training samples, under which designs linear in the state are also fitted (0, the plain fit, is always one)
    state_noise: tuple[float, ...] = checked((0.01, 0.03, 0.1), list_of(POSITIVE, nonempty=False))
    # s, free-run horizons of the validation score
    horizons_s: tuple[float, ...] = checked((0.5, 1.0), list_of(samples()))
    start_stride_s: float = checked(2.5, samples())  # s between validation rollout starts in a part
    # w of the score: w · one-step log ratio + (1 − w) · free-run log ratio. 0.25 chosen on validation (paper preset,
    # issue 33): at 0.5 relu-net's validation ω error at 0.5 s stayed 1.5× the MLP's (0.45 against 0.30 rad/s)
    one_step_weight: float = checked(0.25, interval("[0, 1]"))
    # coordinate-descent sweeps over the six components (stops early when none changes)
    passes: int = checked(2, POSITIVE_INT)


@dataclasses.dataclass(frozen=True)
class ReluRecipe(Checked):
    """Every hyper-parameter of one relu-net training run (units and meaning beside each)."""

    name: str = checked("paper", one_of(RELU_RECIPES))
    hidden_units: int = checked(PAPER_HIDDEN_UNITS, POSITIVE_INT)  # N, hidden units per head (Section V-D)
    steps: int = checked(200_000, POSITIVE_INT)  # SGD iterations; all six heads step together (Section V-B)
    batch_size: int = checked(100, POSITIVE_INT)  # examples per minibatch, per head (Section V-B)
    # "momentum": SGD + heavy-ball momentum (paper) | "adam"
    optimizer: str = checked("momentum", one_of(("momentum", "adam")))
    # Peak learning rate for our loss (mean squared error over the minibatch, inputs as the
    # network sees them: raw for paper, standardised for fast). See paper_recipe().
    learning_rate: float = checked(1e-9, POSITIVE)
    momentum: float = checked(0.95, interval("[0, 1)"))  # heavy-ball coefficient (Section V-B)
    # "halve": ×0.5 at decay_step (paper) | "cosine": warm-up then cosine to 0
    schedule: str = checked("halve", one_of(("halve", "cosine")))
    decay_step: int = checked(100_000, NONNEGATIVE_INT)  # step at which "halve" halves the learning rate
    warmup_steps: int = checked(0, NONNEGATIVE_INT)  # linear warm-up steps for "cosine"
    # Train on (p − mean) / std of the training windows and on residual targets divided by
    # their per-head std; both folded into W, B, w, b at the end (params act on raw p, f units).
    standardise: bool = checked(False, BOOL)
    # exemplar W_i, B_i divided by |W_i|² (same hyperplane, O(1) activations)
    unit_gain: bool = checked(False, BOOL)
    # "exemplar" (Section V-C) | "gaussian" (the ablation)
    init: str = checked("exemplar", one_of(("exemplar", "gaussian")))
    gaussian_scale: float = checked(0.01, POSITIVE)  # std of W under gaussian init (in the network's input units)
    chunk: int = checked(500, POSITIVE_INT)  # steps per jitted lax.scan call (the progress bar ticks per chunk)
    # steps between validation RMS checks (best-on-validation per head)
    eval_every: int = checked(10_000, POSITIVE_INT)
    checkpoint_every: int = checked(10_000, POSITIVE_INT)  # steps between orbax checkpoints (and one at the end)
    max_to_keep: int = checked(2, POSITIVE_INT)  # checkpoints kept on disk
    exemplar_pool: int = checked(65_536, POSITIVE_INT)  # training windows gathered to draw exemplars from
    # Operand type of the two big matmuls of a step (fp32 accumulation either way):
    # "bfloat16" (1.5-1.9x faster on a CPU with bf16 matmul units, 1.2-1.6x slower on an AVX2-only one)
    # | "float32". Always this setting, never a timing; a backend that cannot run bf16 matmuls at all
    # falls back to float32 with a warning.
    matmul_dtype: str = checked("float32", one_of(MATMUL_DTYPES))
    # The frozen base of Eq. 6: "quadratic-lag" (the paper's P, Q) | "auto": per component, the closed-form
    # model of BASE_CANDIDATES, plain or fitted under state noise, with the best validation score one step
    # ahead and in free runs | "auto-one-step": per component, the lowest one-step validation RMS (beyond the paper).
    base: str = checked("quadratic-lag", one_of(RELU_BASES))
    base_choice: BaseChoice = BaseChoice()  # what "auto" scores and tries
    # Each head trains on windows with the state noise its component's base was fitted under (its target still
    # f̃: the base's share moves with the noise), so the heads cannot win back the differencing the base gave up
    head_state_noise: bool = checked(False, BOOL)
    # What η reads: "window" the whole p_t (Eq. 7) | "current" only x_t, y_t (the no-history ablation)
    net_inputs: str = checked("window", one_of(("window", "current")))
    # The output layer w, b at the start of training: "zero" (the untrained model is its base,
    # Section V-C) | "ridge": closed-form ridge on the exemplar hidden layer, λ per head from
    # ridge_lambdas on validation (helijax.training.relu_ridge; beyond the paper).
    output_init: str = checked("zero", one_of(("zero", "ridge")))
    # training windows the ridge's normal equations are accumulated over
    ridge_rows: int = checked(16_384, POSITIVE_INT)
    # relative ridge λ grid (see relu_ridge)
    ridge_lambdas: tuple[float, ...] = checked((1e-3, 1e-2, 1e-1), list_of(NONNEGATIVE))
    # validation windows scored during training (a fixed subsample; 0: the whole split)
    val_rows: int = checked(0, NONNEGATIVE_INT)
    # early stopping: stop after this many validations without a new best (0: never)
    patience: int = checked(0, NONNEGATIVE_INT)
    # Work budget of training, in example-unit gradients per head: steps × batch_size × N (None: no
    # plan, run `steps` at `hidden_units`). N, the ridge λ and the steps are chosen within it from the
    # data and this recipe alone (helijax.training.relu_budget): the same plan on every machine.
    work_budget: float | None = checked(None, optional(POSITIVE))
    # Opt-in wall-clock budget of the whole fit in seconds (None: none). Set, it replaces the work
    # budget: the plan then depends on the machine and its load, and is recorded so that a resume or
    # ``fit --plan RUN/model.json`` replays it exactly.
    budget_s: float | None = checked(None, optional(POSITIVE))
    # Planned runs take at most this many passes over the training windows (None: no cap): the schedule's
    # length follows the data (fast: 15, which the paper's data size reaches at its 5 000 steps of 400).
    max_epochs: float | None = checked(None, optional(POSITIVE))
    # The plan steps N down its grid while fewer than this fraction of ``steps`` would fit (at the
    # paper's data size N = 1000 with all its steps validates as well as N = 2500 and costs 0.4 of a step).
    budget_min_fraction: float = checked(0.9, interval("[0, 1]"))
    # A run that blows up (non-finite, or validation past the loop's blow-up ratio) is rewound to its last
    # good state and continued at ``backoff`` × its learning rate, at most ``retries`` times (recorded in
    # the history); 0: a blow-up ends the fit with an error (the paper recipe: Section V-B has no such rule).
    backoff: float = checked(0.25, interval("(0, 1)"))
    retries: int = checked(0, NONNEGATIVE_INT)

    @property
    def planned(self) -> bool:
        """Whether N and the steps are planned (a work or a wall-clock budget) rather than given."""
        return self.budget_s is not None or self.work_budget is not None

    def cross_checks(self, rate_hz):
        if self.schedule == "cosine" and self.warmup_steps >= self.steps:
            yield "warmup_steps", f"must be below steps ({self.steps}) under the cosine schedule"
        for field in ("eval_every", "checkpoint_every"):
            if getattr(self, field) % self.chunk:
                yield field, f"must be a multiple of chunk ({self.chunk})"

    def optimizer_config(self) -> OptimizerConfig:
        if self.optimizer == "momentum":
            name, momentum = "sgd", self.momentum
        else:
            name, momentum = "adam", 0.0
        schedule = "halve" if self.schedule == "halve" else "warmup_cosine"
        return OptimizerConfig(name=name, learning_rate=self.learning_rate, schedule=schedule, steps=self.steps,
                               decay_step=self.decay_step, warmup_steps=self.warmup_steps, momentum=momentum)


# The fast recipe's work budget, in example-unit gradients per head (steps × batch × N): N = 500 for all of its
# 5 000 steps of 400, the best plan the wall-clock budget found on the paper's data (README's speed section).
# About 2 min of training on the 2-core AVX2 CPU in fp32; a data set small enough for the max_epochs cap
# affords more units.
FAST_WORK_BUDGET = 5_000 * 400 * 500


def paper_recipe(**overrides) -> ReluRecipe:
    """Section V-B literally: SGD + momentum 0.95, B = 100, 200 000 steps, lr halved at 100 000, N = 2500, raw p.

    The learning rate is the one value that cannot be copied. Our loss is the mean
    squared error over the minibatch (Eq. 2); the stable step of SGD with momentum
    on raw windows is set by the output layer's curvature, which with exemplar
    weights grows like N·E|p|⁴. On the simulator's 50 Hz windows the paper's 1e-8
    sits close to the stability edge of SGD with momentum 0.95 at N = 2500 (the
    report's init ablation computes the edge) and blows the validation RMS up;
    1e-9 is the largest power of ten that is stable and learns. We use it and
    keep everything else literal; the NaN and blow-up guards stop a run on data
    with larger windows, and ``--learning-rate``
    overrides it. The two big matmuls take bf16 operands (fp32 accumulation, fp32
    parameters and momentum).
    """
    return dataclasses.replace(ReluRecipe(name="paper", matmul_dtype="bfloat16"), **overrides)


def fast_recipe(**overrides) -> ReluRecipe:
    """Ours: standardised inputs and targets, unit-gain exemplars, Adam with warm-up + cosine, minibatches of 400 at
    twice fast's old rate (5 000 steps: the samples of the paper's 20 000 × 100 in a quarter of the steps, 1.9x
    the work per step), planned within a work budget (N, output weight decay and steps chosen on validation
    from the data alone; see relu_budget), from a closed-form ridge output layer, validated on a fixed
    subsample with early stopping. fp32 matmuls: the same arithmetic on every CPU (``--matmul-dtype
    bfloat16`` is faster where the CPU has bf16 units)."""
    base = ReluRecipe(name="fast", steps=5_000, batch_size=400, optimizer="adam", learning_rate=2e-3,
                      schedule="cosine", warmup_steps=500, standardise=True, unit_gain=True, eval_every=500,
                      chunk=100, checkpoint_every=1_000, matmul_dtype="float32", base="auto", output_init="ridge",
                      ridge_rows=8192, val_rows=8192, patience=5, work_budget=FAST_WORK_BUDGET, max_epochs=15.0,
                      retries=3)
    return dataclasses.replace(base, **overrides)


def tiny_recipe(**overrides) -> ReluRecipe:
    """A CI-sized run: N = 32, 300 steps, fp32 matmuls (exact golden values), everything else like ``fast``."""
    base = fast_recipe(name="tiny", hidden_units=32, steps=300, batch_size=32, warmup_steps=20, chunk=50,
                       eval_every=100, checkpoint_every=100, exemplar_pool=4096, matmul_dtype="float32",
                       work_budget=None, val_rows=0, patience=0, output_init="zero", learning_rate=1e-3)
    return dataclasses.replace(base, **overrides)


def relu_recipe(name: str, **overrides) -> ReluRecipe:
    """``paper`` | ``fast`` | ``tiny`` with overrides."""
    makers = {"paper": paper_recipe, "fast": fast_recipe, "tiny": tiny_recipe}
    if name not in makers:
        raise HelijaxError(f"unknown recipe {name!r}; choose one of {', '.join(RELU_RECIPES)}")
    return makers[name](**overrides)


def with_steps(recipe: ReluRecipe, steps: int | None) -> ReluRecipe:
    """``recipe`` shortened to ``steps``, keeping the schedule's shape and whole chunks."""
    if steps is None or steps == recipe.steps:
        return recipe
    recipe = dataclasses.replace(recipe, budget_s=None, work_budget=None)  # a step count given is run, not planned
    chunk = min(recipe.chunk, steps)
    steps = max(chunk, steps // chunk * chunk)
    every = max(chunk, (steps // 4) // chunk * chunk)  # validate (and checkpoint) four times a run
    return dataclasses.replace(recipe, steps=steps, chunk=chunk, decay_step=max(1, steps // 2),
                               warmup_steps=min(recipe.warmup_steps, steps // 10), eval_every=every,
                               checkpoint_every=every)


# ----------------------------------------------------------------------------- beyond the paper: relu-deep

DEEP_HEADS = ("shared", "six")
DEEP_TRAINING = ("block", "joint")


@dataclasses.dataclass(frozen=True)
class DeepConfig(Checked):
    """Architecture and AdamW recipe of ``relu-deep``.

    Defaults L = 2, M = 256, shared, block: the best one-step test RMS among the
    shared/block points of ``make sweep-depth`` on the simulator's paper preset.
    """

    depth: int = checked(2, NONNEGATIVE_INT)  # hidden ReLU layers L (0: linear head on the standardised window)
    width: int = checked(256, POSITIVE_INT)  # units per hidden layer
    # "shared": one trunk, 6 outputs; "six": six vmapped nets, 1 output each
    heads: str = checked("shared", one_of(DEEP_HEADS))
    # "block": QL frozen (paper's block-coordinate step); "joint": QL trained too
    training: str = checked("block", one_of(DEEP_TRAINING))
    # the closed-form base under η: "quadratic-lag" (Eq. 5) | "auto": relu-net's base chosen for the free run
    # (helijax.models.base_choice) | "auto-one-step": per component, one step ahead alone
    base: str = checked("quadratic-lag", one_of(RELU_BASES))
    steps: int = checked(6000, POSITIVE_INT)  # Adam steps
    batch_size: int = checked(256, POSITIVE_INT)  # examples per step
    # peak Adam step size (per standardised unit); cosine decay to 1 %
    learning_rate: float = checked(1e-3, POSITIVE)
    warmup_steps: int = checked(200, NONNEGATIVE_INT)  # linear warm-up steps
    weight_decay: float = checked(1e-5, NONNEGATIVE)  # decoupled (AdamW) decay on weights, per step × lr
    # steps per jitted lax.scan chunk; validation RMS checked after each
    chunk_steps: int = checked(500, POSITIVE_INT)
    # keep the chunk-end params with the lowest validation RMS (early stopping)
    select_best: bool = checked(True, BOOL)
    max_to_keep: int = checked(2, POSITIVE_INT)  # checkpoints kept on disk

    def cross_checks(self, rate_hz):
        if self.warmup_steps >= self.steps:
            yield "warmup_steps", f"must be below steps ({self.steps})"

    def optimizer_config(self) -> OptimizerConfig:
        return OptimizerConfig(name="adamw", learning_rate=self.learning_rate, schedule="warmup_cosine",
                               steps=self.steps, warmup_steps=self.warmup_steps, end_fraction=0.01,
                               weight_decay=self.weight_decay)


def tiny_deep(**overrides) -> DeepConfig:
    """CI-sized relu-deep: a few hundred steps of a small net."""
    return dataclasses.replace(DeepConfig(width=32, steps=300, batch_size=64, chunk_steps=100, warmup_steps=20),
                               **overrides)


@dataclasses.dataclass(frozen=True)
class MultistepConfig(Checked):
    """K-step fine-tuning recipe (Adam, clipped) for ``relu-deep`` and ``relu-net`` (``relu-net-ms``).

    The fields after ``max_to_keep`` are read by relu-net's fine-tune only
    (:func:`helijax.training.multistep.fine_tune_relu`); :func:`relu_multistep` is its default.
    """

    # K_r, samples per training rollout (0.5 s at 50 Hz); 1 = the one-step loss
    rollout_steps: int = checked(25, POSITIVE_INT)
    # λ, weight of the state term (dimensionless; both terms are unit-scale)
    state_weight: float = checked(0.0, NONNEGATIVE)
    steps: int = checked(1500, POSITIVE_INT)  # Adam steps
    batch_size: int = checked(64, POSITIVE_INT)  # rollouts per step
    learning_rate: float = checked(2e-4, POSITIVE)  # Adam step size; cosine decay to 10 %
    clip_norm: float = checked(1.0, POSITIVE)  # global gradient-norm clip (long rollouts can spike)
    training: str = checked("block", one_of(DEEP_TRAINING))  # "block": η only; "joint": η and QL's coefficients
    chunk_steps: int = checked(250, POSITIVE_INT)  # steps per jitted chunk; validation checked after each
    # keep the chunk-end params with the lowest validation rollout loss
    select_best: bool = checked(True, BOOL)
    max_to_keep: int = checked(2, POSITIVE_INT)  # checkpoints kept on disk
    # relu-net only:
    # K_r of each stage, each trained ``steps``; (): one stage at rollout_steps
    curriculum: tuple[int, ...] = checked((), list_of(POSITIVE_INT, nonempty=False))
    # operand type of η's first-layer matmuls (fp32 accumulation): bfloat16 | float32
    matmul_dtype: str = checked("float32", one_of(MATMUL_DTYPES))
    # s after each validation start where rollouts are scored
    val_horizons_s: tuple[float, ...] = checked((0.5, 1.0, 2.0), list_of(samples()))
    # s between validation rollout starts in a part; None: t0 = K only
    val_start_stride_s: float | None = checked(None, optional(samples()))
    # weight of the one-step term in the selection score (the rollout term: 1)
    val_one_step_weight: float = checked(1.0, NONNEGATIVE)
    # validation windows of the one-step term (evenly spaced over the split)
    val_one_step_examples: int = checked(4096, POSITIVE_INT)

    def optimizer_config(self) -> OptimizerConfig:
        return OptimizerConfig(name="adam", learning_rate=self.learning_rate, schedule="cosine",
                               steps=max(self.steps, 1), end_fraction=0.1, clip_norm=self.clip_norm)


def relu_multistep(**overrides) -> MultistepConfig:
    """relu-net-ms: relu-net's η heads and its base's coefficients through their own rollouts, K_r = 10 -> 25
    (0.2, 0.5 s at 50 Hz), 200 Adam steps of 16 rollouts each at 5e-5, fp32 matmuls (the same arithmetic on every CPU).

    Chosen on validation on the paper preset (issue 33), from relu-net on its free-run base: the old default
    (η only, K_r = 5 -> 10 -> 25, 100 steps at 2e-4) improved no stage's validation score (the one-step start was
    kept); at 5e-5 and 200 steps the K_r = 10 stage lowered it to 0.958 (η and base) and 0.962 (η only), and the
    K_r = 25 and 50 (1 s) stages never did, so the curriculum stops at 25. A K-step gradient of relu-net streams its
    first layer three times per predicted sample: small batches.
    """
    base = MultistepConfig(curriculum=(10, 25), rollout_steps=25, state_weight=1.0, steps=200, batch_size=16,
                           learning_rate=5e-5, chunk_steps=100, matmul_dtype="float32", training="joint")
    return dataclasses.replace(base, **overrides)


@dataclasses.dataclass(frozen=True)
class ReluMultistepRecipe(Checked):
    """``relu-net-ms``: relu-net fitted one step ahead by ``recipe``, then its η heads K-step fine-tuned."""

    recipe: ReluRecipe = dataclasses.field(default_factory=lambda: fast_recipe())
    multistep: MultistepConfig = dataclasses.field(default_factory=lambda: relu_multistep())

    @property
    def max_to_keep(self) -> int:
        return self.recipe.max_to_keep


# ----------------------------------------------------------------------------- beyond the paper: the generic MLP


@dataclasses.dataclass(frozen=True)
class MLPConfig(Checked):
    """The generic MLP a user tries first (the defaults of scikit-learn's MLPRegressor(256, 256), in JAX)."""

    hidden: tuple[int, ...] = checked((256, 256), list_of(POSITIVE_INT))  # units per hidden ReLU layer
    steps: int = checked(20_000, POSITIVE_INT)  # AdamW steps at most (early stopping usually ends sooner)
    batch_size: int = checked(200, POSITIVE_INT)  # examples per step (MLPRegressor: min(200, n))
    learning_rate: float = checked(1e-3, POSITIVE)  # Adam step size (MLPRegressor's default), constant
    # decoupled weight decay per step × lr (MLPRegressor's alpha, as AdamW)
    weight_decay: float = checked(1e-4, NONNEGATIVE)
    chunk_steps: int = checked(500, POSITIVE_INT)  # steps per jitted chunk; validation RMS checked after each
    # early stopping: stop after this many validations without improvement
    patience: int = checked(10, POSITIVE_INT)
    max_to_keep: int = checked(2, POSITIVE_INT)  # checkpoints kept on disk
    # i.i.d. Gaussian noise on every v, ω entry of a training window, this fraction of the channel's std on train
    # (targets unchanged): a free run hands the model windows of its own, imperfect states (0: off)
    state_noise: float = checked(0.0, NONNEGATIVE)

    def optimizer_config(self) -> OptimizerConfig:
        return OptimizerConfig(name="adamw", learning_rate=self.learning_rate, schedule="constant", steps=self.steps,
                               weight_decay=self.weight_decay)


def tiny_mlp(**overrides) -> MLPConfig:
    """CI-sized MLP: two layers of 32 units, a few hundred steps."""
    return dataclasses.replace(MLPConfig(hidden=(32, 32), steps=300, batch_size=64, chunk_steps=100), **overrides)


# ----------------------------------------------------------------------------- rollouts (multi-step evaluation)


@dataclasses.dataclass(frozen=True)
class Envelope(Checked):
    """States a rollout may reach before it is stopped and counted as diverged: ``|v| ≤ max_speed``, ``|ω| ≤ max_rate``.

    A rollout's envelope normally comes from its data (:func:`helijax.rollout.data_envelope`): a
    multiple of the training split's largest |v| and |ω|, so a vehicle that flies at 80 m/s is
    scored like one that flies at 15. The old fixed envelope (60 m/s, 20 rad/s) is
    ``Envelope(60.0, 20.0)``.
    """

    max_speed: float = checked(dataclasses.MISSING, POSITIVE)  # m/s, |v| (body frame)
    max_rate: float = checked(dataclasses.MISSING, POSITIVE)  # rad/s, |ω| (body frame)


@dataclasses.dataclass(frozen=True)
class RolloutConfig(Checked):
    """What to simulate and where to score it."""

    horizon_s: float = checked(5.0, samples())  # s, length of each rollout (the longest reported horizon)
    # s between start points in a part; None: only t0 = K. 2.5 s: two 5 s rollouts per 10 s part (t0 = H, H + 2.5 s)
    start_stride_s: float | None = checked(2.5, optional(samples()))
    # s; Abbeel et al. 2005; Mohajerin & Waslander 2019 (1.9 s); temporal-convolution quadrotor work (0.9 s)
    report_horizons_s: tuple[float, ...] = checked((0.5, 1.0, 2.0, 5.0), list_of(samples()))
    curve_every_s: float = checked(0.1, samples())  # s, resolution of the error-against-horizon curve
    # Where a rollout counts as diverged. None: from the data, envelope_multiple × the training split's
    # largest |v| and |ω|, and at least envelope_margin above them (helijax.rollout.data_envelope);
    # an Envelope: that one, fixed.
    envelope: Envelope | None = None
    envelope_multiple: float = checked(2.0, interval("[1, inf)"))
    # m/s, rad/s
    envelope_margin: tuple[float, float] = checked((5.0, 2.0), list_of(NONNEGATIVE, length=2))

    def cross_checks(self, rate_hz):
        if max(self.report_horizons_s) > self.horizon_s + 1e-9:
            yield "report_horizons_s", f"must each be at most horizon_s ({self.horizon_s:g} s)"


ROLLOUT = RolloutConfig()  # the default rollout evaluation


# ----------------------------------------------------------------------------- sweeps


@dataclasses.dataclass(frozen=True)
class DepthSweep(Checked):
    """``make sweep-depth``: relu-deep depth, heads, training, and K-step fine-tunes of one point."""

    # hidden ReLU layers L swept (shared trunk, block training)
    depths: tuple[int, ...] = checked((0, 1, 2, 3), list_of(NONNEGATIVE_INT))
    width: int = checked(256, POSITIVE_INT)  # units per hidden layer
    steps: int = checked(6000, POSITIVE_INT)  # Adam steps per one-step fit
    batch_size: int = checked(256, POSITIVE_INT)  # examples per Adam step
    # L at which six-heads vs shared and joint vs block are compared (a relu-deep fit: L ≥ 1)
    compare_depth: int = checked(2, POSITIVE_INT)
    # K_r samples per training rollout (0.2 s, 0.5 s at 50 Hz)
    multistep_steps: tuple[int, ...] = checked((10, 25), list_of(POSITIVE_INT))
    multistep_state_weight: float = checked(0.0, NONNEGATIVE)  # λ of the K-step loss
    multistep_train_steps: int = checked(1500, POSITIVE_INT)  # Adam steps of each fine-tune
    rollout_stride_s: float = checked(2.0, samples())  # s between rollout starts in a test part


GENERALITY_LINE = Domain(lambda v, r: (len(v) == 3 and NAME.test(v[0], r) and v[1] in SIM_AIRFRAMES
                                       and interval("(0, 1]").test(v[2], r)),
                         "a [label, airframe, fraction] line",
                         f"[label, airframe, fraction] lines (airframe one of {', '.join(SIM_AIRFRAMES)}, "
                         "fraction in (0, 1])")


@dataclasses.dataclass(frozen=True)
class GeneralitySweep(Checked):
    """``make generality``: every model on unseen airframes and on less data, with the generic MLP to beat."""

    # (label, airframe, fraction of the training parts kept); validation and test splits stay whole
    lines: tuple[tuple[str, str, float], ...] = checked((("n9, all training parts", "n9", 1.0),
                                                         ("n9, 25 % of them", "n9", 0.25),
                                                         ("n9, 6 % of them", "n9", 0.06),
                                                         ("R-MAX class", "rmax", 1.0), ("450 electric", "450", 1.0)),
                                                        list_of(GENERALITY_LINE))
    # an opt-in wall-clock budget of relu-net per line, s (None: the work plan)
    relu_budget_s: float | None = checked(None, optional(POSITIVE))
    deep_steps: int = checked(3000, POSITIVE_INT)  # relu-deep steps per line


# ----------------------------------------------------------------------------- MPC in the loop (issue 13 §3)
# A receding-horizon controller flies the simulator with a learned model (helijax.mpc).


@dataclasses.dataclass(frozen=True)
class MpcCost(Checked):
    """The controller's stage cost: each term is (error / scale)², so an error of one scale costs 1.

    The state scales say what matters equally: 1 m of position, 2 m/s of
    velocity, 15° of attitude and 2 rad/s of rate. The control terms are kept
    weak: an aerobatic reference needs full cyclic for a flip, and an effort term
    that fights it would make even a perfect model trade tracking for stick (a
    ceiling that is not one). The stick-rate term keeps the plan smooth where the
    models were fitted (|u̇| of a few per second in the pilot's data).
    """

    position_m: float = checked(1.0, POSITIVE)  # m, world position error costing 1
    velocity_m_s: float = checked(2.0, POSITIVE)  # m/s, world velocity error costing 1
    attitude_deg: float = checked(15.0, POSITIVE)  # deg, attitude error (angle to the reference) costing 1
    rate_rad_s: float = checked(2.0, POSITIVE)  # rad/s, body-rate error costing 1
    effort: float = checked(2.0, POSITIVE)  # stick units, |u − u_trim| costing 1 (weak: see above)
    # 1/s, |u̇| (backward difference at the model rate) costing 1
    stick_rate_per_s: float = checked(10.0, POSITIVE)
    terminal_weight: float = checked(5.0, NONNEGATIVE)  # × the state terms of the horizon's last step


@dataclasses.dataclass(frozen=True)
class MpcSolver(Checked):
    """Gradient shooting: projected Adam on the plan, warm-started from the previous solve."""

    horizon_s: float = checked(0.7, samples())  # s, prediction horizon (35 steps at the model's 50 Hz)
    # Hz, solves per second (50: every control step; 10: every fifth, the plan's next controls flown in between,
    # as a real-time controller with a slow model would)
    replan_hz: float = checked(10.0, divides_rate())
    iterations: int = checked(10, POSITIVE_INT)  # Adam steps per solve (10 at 10 Hz costs what 2 at 50 Hz do: at_rate)
    # Adam steps of a flight's first solve (cold start at trim sticks)
    first_iterations: int = checked(30, POSITIVE_INT)
    learning_rate: float = checked(0.03, POSITIVE)  # stick units, Adam's step size
    # Adam's first-moment decay (short memory: the optimum moves every control step)
    beta1: float = checked(0.5, interval("[0, 1)"))
    beta2: float = checked(0.99, interval("[0, 1)"))  # Adam's second-moment decay

    def at_rate(self, replan_hz: float, iterations: int | None = None) -> "MpcSolver":
        """This solver replanning at ``replan_hz``, with ``iterations`` Adam steps per solve, or, when None, as many
        as keep its Adam steps per second (10 at 10 Hz is 2 at 50 Hz: the same gradient budget, so a faster
        replan costs no more per second of flight; at least 1). The first solve of a flight keeps its count."""
        if not POSITIVE.holds(replan_hz, None):
            raise HelijaxError(f"MPC replanning rate must be {POSITIVE.describe(None)} (got {replan_hz})")
        if iterations is None:
            iterations = max(1, int(round(self.iterations * self.replan_hz / replan_hz)))
        return dataclasses.replace(self, replan_hz=float(replan_hz), iterations=int(iterations))


MPC_STICK_GUARDS = ("box", "data")


@dataclasses.dataclass(frozen=True)
class MpcGuard(Checked):
    """What keeps the controller inside its model's data (:mod:`helijax.mpc.guards`); the defaults guard nothing.

    On test data, which lies inside the training data's range, none of these changes a
    one-step or free-run score: they act in the controller's copy of the model only.
    """

    # "box": the simulator's [−1, 1] | "data": each stick within its range in the training split
    sticks: str = checked("box", one_of(MPC_STICK_GUARDS))
    # limit each stick's |u̇| to its largest in the training split (quantile below)
    stick_rate: bool = checked(False, BOOL)
    # the quantile of |u̇| on train that bounds the rate (1: the largest)
    rate_quantile: float = checked(1.0, interval("(0, 1]"))
    # clip every window feature (v, ω, u, u̇) to its training range before the model
    clamp_inputs: bool = checked(False, BOOL)

    @property
    def any(self) -> bool:
        return self.sticks != "box" or self.stick_rate or self.clamp_inputs


@dataclasses.dataclass(frozen=True)
class MpcEnvelope(Checked):
    """Where a closed-loop flight counts as lost ("left the envelope"); it is stopped there.

    Speed, rate and rotor-speed limits are those at which the data generator
    discards a part (helijax.sim.generate.ENVELOPE); the tracking limits say the
    vehicle is no longer on its task.
    """

    max_position_error_m: float = checked(10.0, POSITIVE)  # m, distance from the reference position
    max_attitude_error_deg: float = checked(90.0, POSITIVE)  # deg, angle to the reference attitude
    max_speed_m_s: float = checked(40.0, POSITIVE)  # m/s, |v|
    max_rate_rad_s: float = checked(15.0, POSITIVE)  # rad/s, |ω|
    rotor_speed_range: tuple[float, float] = checked((0.6, 1.3), increasing_pair(POSITIVE))  # × nominal rotor speed


def _uniform_range(v, r) -> bool:
    i, lo, hi = v
    return NONNEGATIVE_INT.test(i, r) and i < MANEUVER_UNIFORMS and interval("[0, 1]").test(lo, r) and lo <= hi <= 1


UNIFORM_RANGE = Domain(_uniform_range, "an [index, lo, hi] range",
                       "[index, lo, hi] ranges with 0 ≤ index < the family's uniforms and 0 ≤ lo ≤ hi ≤ 1")


@dataclasses.dataclass(frozen=True)
class MpcTask(Checked):
    """One closed-loop task: a reference to fly for a while, in gusts."""

    name: str = checked(dataclasses.MISSING, NAME)  # label in tables and figures
    # "hold" (fixed hover point and heading) or a maneuver family (helijax.sim.maneuvers.NAMES)
    reference: str = checked(dataclasses.MISSING, one_of(("hold", *MANEUVER_FAMILIES)))
    # s, flight length (a data part's length: three flips, two funnel circles)
    seconds: float = checked(10.0, samples())
    gust_scale: float = checked(1.0, NONNEGATIVE)  # × the simulator's gust σ (0.6 m/s per axis, τ 1.5 s)
    upright: bool = checked(True, BOOL)  # fly the library's inverted variants (30 % of funnels) upright
    # (index, lo, hi): the family's uniform prm[index] drawn in [lo, hi] instead of [0, 1] (the aggressive end of
    # its range)
    prm_ranges: tuple[tuple[int, float, float], ...] = checked((), list_of(UNIFORM_RANGE, nonempty=False))


# The paper's aerobatics at full aggressiveness (helijax.sim.maneuvers; uniforms narrowed to the hard end).
MPC_FLIPS = MpcTask("flips", "flips", prm_ranges=((8, 0.0, 0.5), (9, 0.0, 0.5)))  # a flip every 2.6–3.3 s, 1.8–2.2 s
MPC_ROLLS = MpcTask("rolls", "rolls", prm_ranges=((8, 0.0, 0.5), (9, 0.0, 0.5), (12, 0.5, 1.0)))  # and 4–8 m/s
MPC_TICTOCS = MpcTask("tictocs", "tictocs", upright=False,
                      prm_ranges=((8, 0.5, 1.0), (9, 0.5, 1.0), (10, 0.0, 0.5)))  # ±0.6–0.8 rad at 0.75–1 Hz
MPC_FUNNEL = MpcTask("funnel", "funnels", prm_ranges=((8, 0.5, 1.0), (9, 0.0, 0.5)))  # 7–9 m/s on R 3–4.5 m
MPC_LOOP = MpcTask("loop", "loops")  # vertical circles, R 6–8 m at 11–14 m/s


@dataclasses.dataclass(frozen=True)
class ReluCompressConfig(Checked):
    """relu-net compressed for the controller (helijax.models.relu_compress): dead units dropped, always-on units
    folded into a linear term, a data-weighted low-rank first layer whose rank is chosen on the validation split."""

    # rank grid, smallest tried first
    ranks: tuple[int, ...] = checked((8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256), list_of(POSITIVE_INT))
    # validation one-step RMS may grow by at most this fraction, every component (the issue allows 1 % on one-step
    # and 2 s rollouts; one-step is held tighter so the rollouts stay inside too)
    one_step_tolerance: float = checked(0.002, POSITIVE)
    # fold units active on every training window into a linear term (exact there)
    fold_always_on: bool = checked(True, BOOL)
    # weight each unit by |w_n| / its head's training one-step RMS (else by 1)
    weight_by_error: bool = checked(True, BOOL)
    # × the largest eigenvalue of E[p pᵀ]: directions below it carry no data
    eigen_floor: float = checked(1e-12, POSITIVE)


MPC_BASELINES = ("zero-stick", "trim-stick")


# the report's rows: every registered model and the study's K-step relu-deep (a row, not a registry model)
MPC_ROWS = (*MODEL_NAMES, "relu-deep-multistep")


@dataclasses.dataclass(frozen=True)
class MpcConfig(Checked):
    """``helijax mpc`` and the report's MPC table: tasks, seeds, controller, plant."""

    # make reproduce's cut (make mpc: all five; the stage's cost is mostly compilation, so two tasks of 4 seeds
    # keep it near the ~2 min the old 3 s table took)
    tasks: tuple[MpcTask, ...] = checked((MPC_FLIPS, MPC_FUNNEL), Domain(lambda v, _: len(v) > 0, "a non-empty list"))
    # flights per task (each its own draw of the maneuver, gusts, vibration and sensor errors); two at least for
    # each cell's interval
    seeds: int = checked(4, at_least(2))
    models: tuple[str, ...] = checked(("linear-accel", "quadratic-lag", "relu-net", "relu-net-ms", "relu-deep",
                                       "relu-deep-multistep", "mlp"), list_of(one_of(MPC_ROWS)))  # report rows
    # also fly the ideal controller: the simulator as its own model (oracle hidden states)
    ideal: bool = checked(True, BOOL)
    # open-loop rows: u = 0, u = hover-trim sticks
    baselines: tuple[str, ...] = checked(("zero-stick", "trim-stick"), list_of(one_of(MPC_BASELINES), nonempty=False))
    cost: MpcCost = MpcCost()
    solver: MpcSolver = MpcSolver()
    envelope: MpcEnvelope = MpcEnvelope()
    # what keeps each model's controller inside its data: each stick's |u̇| at most its 0.99 quantile on train,
    # chosen on seed-1 flights (issue 34; the report flies seed 0) among no guard, the data's stick range, the
    # clamp, all three, and the rate at the quantiles 1, 0.999, 0.99: the lowest cost for 6 of the 7 models, and
    # no flight lost by any
    guard: MpcGuard = MpcGuard(stick_rate=True, rate_quantile=0.99)
    warmup_s: float = checked(3.0, NONNEGATIVE)  # s, the reference pilot's flight before t = 0 (a data part's warm-up)
    # what every controller sees: "estimate" (the onboard EKF's, as the data's pilot) or "truth" (the exact state:
    # an ablation, not a deployable controller)
    observe: str = checked("estimate", one_of(("estimate", "truth")))
    # RK4 steps per control interval in the ideal controller's model (100 Hz: a fifth of the plant's cost, still
    # stable and accurate for the fastest lag, the 20 ms tail servo)
    ideal_substeps: int = checked(2, POSITIVE_INT)
    confidence: float = checked(0.95, interval("(0, 1)"))  # two-sided level of each cell's interval (Student t)
    timing_repeats: int = checked(10, POSITIVE_INT)  # solves timed per row for its ms per solve (median)
    # the report's controller flies relu-net compressed (helijax.fitted.compress): real time for one vehicle
    # (make bench); off, it flies the uncompressed heads in relu_matmul_dtype
    relu_compressed: bool = checked(True, BOOL)
    relu_compress: ReluCompressConfig = ReluCompressConfig()
    # operand type of relu-net's first-layer matmul in the controller's copy (fp32 accumulation, as its training
    # step): 3x faster gradients for the 30 flights flown together; for one vehicle (batch 1) XLA's fp32 matvec is
    # faster (make bench), so a deployed controller would use "float32"
    relu_matmul_dtype: str = checked("bfloat16", one_of(MATMUL_DTYPES))

    def cross_checks(self, rate_hz):
        names = [t.name for t in self.tasks]
        if len(set(names)) < len(names):
            yield "tasks", f"must have distinct names (got {', '.join(names)})"
        if len({t.seconds for t in self.tasks}) > 1:
            yield "tasks", "must all last the same seconds (their flights are flown together)"

    def task(self, name: str) -> MpcTask:
        """The task called ``name``."""
        for task in self.tasks:
            if task.name == name:
                return task
        raise HelijaxError(f"unknown MPC task {name!r}; choose one of {', '.join(t.name for t in self.tasks)}")


def full_mpc(config: MpcConfig) -> MpcConfig:
    """``make mpc``'s full table: every aerobatic task and more seeds than the report's cut."""
    return dataclasses.replace(config, tasks=(MPC_FLIPS, MPC_ROLLS, MPC_TICTOCS, MPC_FUNNEL, MPC_LOOP), seeds=10)


def tiny_mpc() -> MpcConfig:
    """Seconds-sized MPC for CI: one 1 s hold in gusts, 2 seeds, a 0.3 s horizon, no guard; reproduce flies
    quadratic-lag (tests/test_mpc_guards.py flies the guards)."""
    return MpcConfig(tasks=(MpcTask("hover", "hold", seconds=1.0, gust_scale=2.0),), seeds=2,
                     models=("quadratic-lag",), ideal=False, warmup_s=0.5, timing_repeats=3, guard=MpcGuard(),
                     solver=MpcSolver(horizon_s=0.3, replan_hz=50.0, iterations=2, first_iterations=20,
                                      learning_rate=0.015))


# ----------------------------------------------------------------------------- the study


@dataclasses.dataclass(frozen=True)
class StudyConfig(Checked):
    """One full run of ``make reproduce`` and the sweeps: every setting, composed."""

    name: str = checked(dataclasses.MISSING, NAME)
    # simulator preset used when no DATA directory is given
    sim_preset: str = checked(dataclasses.MISSING, one_of(SIM_PRESETS))
    # simulator airframe used when no DATA directory is given (n9 | rmax | 450)
    sim_vehicle: str = checked("n9", one_of(SIM_AIRFRAMES))
    # How simulated data reaches the study: "stanford" writes it as Stanford logs and imports them
    # (the real data's whole path), "parts" takes the simulator's parts directly.
    sim_via: str = checked("stanford", one_of(("stanford", "parts")))
    protocol: Protocol = PROTOCOL
    linear: LinearConfig = LinearConfig()
    # ReLU training recipe: "fast" (ours) or "paper" (Section V-B)
    relu_recipe: str = checked("fast", one_of(RELU_RECIPES))
    # N per head of the main relu-net (Section V-D)
    relu_hidden_units: int = checked(PAPER_HIDDEN_UNITS, POSITIVE_INT)
    # override the recipe's step count (None: the recipe's own)
    relu_steps: int | None = checked(None, optional(POSITIVE_INT))
    # The init ablation (Section V-C) as the paper ran it: raw inputs, the paper recipe (SGD with
    # momentum), each init at its own largest stable rate and both at the recipe's shared rate.
    init_ablation_hidden_units: int = checked(1000, POSITIVE_INT)  # N per head (the paper used 5000)
    init_ablation_steps: int = checked(2500, POSITIVE_INT)  # SGD steps of each arm
    # The own rate starts at this × the heavy-ball stability edge 2(1 + μ)/λ_max at init. The edge at init is a
    # lower bound on the curvature the run meets (the hidden layer's grows with the output weights): half the edge
    # blew up for both inits on the old and the new simulator, an eighth did for gaussian only. So an arm starts at
    # an eighth and, while it blows up, is retried at ``init_ablation_backoff`` × its rate, so many times.
    init_ablation_stable_fraction: float = checked(0.125, interval("(0, 1]"))
    init_ablation_backoff: float = checked(0.25, interval("(0, 1)"))
    init_ablation_retries: int = checked(3, NONNEGATIVE_INT)
    # The no-history ablation: QL with H = 0 + η on x_t, y_t; QL with H + η on x_t, y_t; the full model.
    history_ablation_hidden_units: int = checked(1000, POSITIVE_INT)  # N per head of each arm
    # steps of each arm (the study's recipe, base quadratic-lag; fast's 625 × 400 windows are the 2 500 × 100 of the
    # recipe before its minibatch grew)
    history_ablation_steps: int = checked(625, POSITIVE_INT)
    # samples of ω in the trivial f_ω extrapolation (the reference row)
    extrapolation_lags: int = checked(6, POSITIVE_INT)
    fig3_parts: int = checked(3, POSITIVE_INT)  # test parts shown in Fig. 3
    fig7_units: int = checked(12, POSITIVE_INT)  # hidden units shown in Fig. 7
    # N grid of reproduce's Fig. 6
    fig6_hidden_units: tuple[int, ...] = checked((10, 100, 500, PAPER_HIDDEN_UNITS), list_of(POSITIVE_INT))
    # ReLU steps per Fig. 6 point in reproduce (fast: 250 × 400 windows; short: the figure shows the trend; make
    # sweep-hidden-units runs the full grid at the recipe's steps)
    fig6_steps: int | None = checked(250, optional(POSITIVE_INT))
    # Fig. 6 grid of make sweep-hidden-units
    sweep_hidden_units: tuple[int, ...] = checked((10, 50, 100, 250, 500, 1000, PAPER_HIDDEN_UNITS, 5000),
                                                  list_of(POSITIVE_INT))
    # s, H grid of make sweep-horizon
    sweep_horizon_s: tuple[float, ...] = checked((0.0, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0), list_of(samples(positive=False)))
    sweep_steps: int | None = checked(None, optional(POSITIVE_INT))  # ReLU steps per sweep point (None: the recipe's)
    # relu-deep of reproduce's beyond-the-paper stage, on relu-net's free-run base: chosen on validation (paper
    # preset, issue 33: one step 1.085 -> 0.894, 2 s attitude 12.3° -> 6.9°, ω at 0.5 s 0.278 -> 0.339 rad/s)
    deep: DeepConfig = DeepConfig(base="auto")
    # the generic MLP, the row to beat, with the free-run treatment relu-net's base gets: state noise α = 0.03
    # chosen on validation among 0, 0.01, 0.03, 0.1 by relu-net's base score (issue 33; paper preset J -0.032,
    # 2 s attitude 11.7° -> 10.8°, ω at 0.5 s 0.319 -> 0.287 rad/s, one step 1.004 -> 1.030)
    mlp: MLPConfig = MLPConfig(state_noise=0.03)
    multistep: MultistepConfig = MultistepConfig(steps=1000)  # its K-step fine-tune (shortened to keep
    # make reproduce under 20 min on 2 cores; its validation loss is nearly flat after 1000 steps)
    relu_multistep: MultistepConfig = relu_multistep()  # relu-net-ms: the main relu-net's K-step fine-tune
    rollout: RolloutConfig = RolloutConfig()  # multi-step evaluation of every model
    depth_sweep: DepthSweep = DepthSweep()  # make sweep-depth
    generality: GeneralitySweep = GeneralitySweep()  # make generality
    mpc: MpcConfig = MpcConfig()  # the report's MPC table (make reproduce; helijax mpc --cut report)
    mpc_full: MpcConfig = full_mpc(MpcConfig())  # make mpc's full table (helijax mpc, default --cut full)

    def cross_checks(self, rate_hz):
        if self.linear.horizon_s is not None and self.linear.horizon_s > self.protocol.horizon_s + 1e-9:
            yield "linear.horizon_s", f"must be at most protocol.horizon_s ({self.protocol.horizon_s:g} s)"

    def recipe(self, name: str | None = None, **overrides) -> ReluRecipe:
        """The study's relu-net recipe ``name`` (default its own) with its N and steps, then ``overrides``."""
        overrides.setdefault("hidden_units", self.relu_hidden_units)
        steps = overrides.pop("steps", self.relu_steps)
        return with_steps(relu_recipe(name or self.relu_recipe, **overrides), steps).validate()


def paper() -> StudyConfig:
    """The paper's protocol (Section V) on the simulator's ``paper`` preset (629 parts of 10 s)."""
    return StudyConfig(name="paper", sim_preset="paper")


def tiny() -> StudyConfig:
    """The paper's study shrunk for CI: every ReLU stage uses one shape (N = 16, 100 steps), so one compile."""
    return StudyConfig(
        name="tiny",
        sim_preset="tiny",
        relu_hidden_units=16,
        relu_steps=100,
        init_ablation_hidden_units=16,
        init_ablation_steps=100,
        history_ablation_hidden_units=16,
        history_ablation_steps=100,
        fig3_parts=2,
        fig7_units=4,
        fig6_hidden_units=(16,),
        fig6_steps=100,
        sweep_hidden_units=(16,),
        sweep_horizon_s=(0.2,),
        sweep_steps=100,
        deep=tiny_deep(base="auto"),
        mlp=tiny_mlp(state_noise=0.03),
        multistep=dataclasses.replace(MultistepConfig(), rollout_steps=5, steps=100, batch_size=16, chunk_steps=50),
        relu_multistep=relu_multistep(curriculum=(5,), steps=20, batch_size=8, chunk_steps=10,
                                      val_horizons_s=(0.5, 1.0), val_one_step_examples=1024),
        rollout=RolloutConfig(horizon_s=1.0, report_horizons_s=(0.5, 1.0)),
        depth_sweep=DepthSweep(depths=(0, 2), width=32, steps=200, batch_size=64, multistep_steps=(10,),
                               multistep_train_steps=60),
        generality=GeneralitySweep(lines=(("n9, all", "n9", 1.0), ("n9, half", "n9", 0.5)),
                                   deep_steps=100),
        mpc=tiny_mpc(),
        mpc_full=tiny_mpc(),
    )


CONFIGS = {"paper": paper, "tiny": tiny}


def get(name: str) -> StudyConfig:
    """The named study config (``paper`` or ``tiny``), its every setting checked."""
    if name not in CONFIGS:
        raise HelijaxError(f"unknown config '{name}' (choose from {', '.join(CONFIGS)})")
    return CONFIGS[name]().validate()
