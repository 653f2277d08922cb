"""relu-net's closed-form base (Eq. 6), chosen per component for the free run as well as one step ahead.

Beyond the paper. The one-step choice (:func:`helijax.models.linear.fit_mixed`) picks
Linear Lag + past states for f_ω: it differences ω, which is nearly exact on logged
windows. In a free run the window holds the model's own ω, the difference returns the
model's last acceleration, and the error feeds back. So ``--base auto`` scores each
option on validation one step ahead *and* in free runs.

Options, per component: each design of ``BASE_CANDIDATES`` fitted by Eq. 2, and each
design that is linear in the state (:data:`NOISY_DESIGNS`) also fitted under **state
noise** α: the least squares expected when every v, ω entry of the window carries i.i.d.
Gaussian noise of std σ_j = α · std_j (std_j that channel's std over the training
samples). The noise is independent of the data, so in expectation only the state
columns' diagonal of XᵀX grows, by n σ_j² (Tikhonov on those columns; XᵀY is
unchanged). A model that differences ω then pays for the noise it amplifies by 1/dt,
which takes away the reward for exact differencing.

Score of a base (lower is better; the one-step choice scores 0):

    J = w · mean_c log(rms_c / rms⁰_c) + (1 − w) · mean_{q, h} log(e_{q,h} / e⁰_{q,h})

rms_c the one-step validation RMS of component c, e_{q,h} the RMS over the validation
rollouts of error q ∈ {position, v, attitude, ω} at horizon h (a rollout that blows up
counts with its error capped: :data:`helijax.models.stepping.ERROR_CAP`), ⁰ the one-step choice's.
Every option's design is a block of one union design, so the rollouts compile once.
Coordinate descent from the one-step choice: each component in turn takes the option
with the lowest J, the others held, for ``passes`` sweeps or until none changes.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from helijax import features
from helijax.configs import BASE_CANDIDATES, BaseChoice, LinearConfig
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import linear, stepping

NOISY_DESIGNS = ("linear-lag", "linear-lag-states")  # f linear in every v, ω of the window: the noisy fit is exact
UNION = linear.MIXED + "+".join(BASE_CANDIDATES)  # every option is a block of this design
ERRORS = ("position", "v", "attitude", "w")


class NoFreeRun(HelijaxError):
    """The validation split has no part long enough for the free-run score."""


@dataclasses.dataclass(frozen=True)
class Option:
    """One way to fit one component: a design and the state noise α it was fitted under (0: plain Eq. 2)."""

    design: str
    noise: float
    coef: np.ndarray  # [D_design, 6] float64, all six components (a component takes its column)
    val_rms: np.ndarray  # [6] one-step validation RMS of each component

    @property
    def name(self) -> str:
        return self.design if self.noise == 0 else f"{self.design} (state noise {self.noise:g})"


def state_columns(model: str, num_lags: int, num_controls: int) -> tuple[np.ndarray, np.ndarray]:
    """Design columns that are a v, ω entry of the window, and their channel (0–5: v_x … ω_z)."""
    cols, chans = [np.arange(6)], [np.arange(6)]  # x_t = [v ω 1] opens every linear design
    if model == "linear-lag-states":
        width = sum(w for _, w in linear.blocks(model, num_lags, num_controls))
        cols.append(np.arange(width - 6 * num_lags, width))  # R_1 … R_K, newest first
        chans.append(np.tile(np.arange(6), num_lags))
    elif model not in NOISY_DESIGNS:
        raise HelijaxError(f"{model} is not linear in the state: its noisy fit has no closed form")
    return np.concatenate(cols), np.concatenate(chans)


def state_std(split) -> np.ndarray:
    """Std of each of v, ω over the split's valid samples ``[6]``."""
    vw = np.asarray(split.xy)[np.asarray(split.parts.valid_mask())][:, :6]
    return np.maximum(np.std(vw, axis=0), 1e-9)


def with_state_noise(G, n: int, model: str, num_lags: int, num_controls: int, sigma_6) -> np.ndarray:
    """XᵀX expected under i.i.d. noise of std ``sigma_6[j]`` on every v, ω entry: ``G + n diag(σ²)`` there."""
    cols, chans = state_columns(model, num_lags, num_controls)
    G = np.array(G, np.float64)
    G[cols, cols] += n * np.asarray(sigma_6, np.float64)[chans] ** 2
    return G


def head_noise(base, train_split) -> tuple[np.ndarray, np.ndarray] | None:
    """What relu-net's heads train under when their base was fitted under state noise (``head_state_noise``).

    ``-> (sigma_HxD, map_HxD)`` on the flat raw window (D = W · F, row-major, oldest row first), or None
    when no component's base has noise: ``sigma`` the std of the noise on each v, ω entry for head h
    (α_h · std_j, zero elsewhere), ``map`` the change of the base's f_h per unit of noise there, so that
    the base on a noisy window is ``base(p) + map · e`` (exact: a noisy component's design is linear
    in the state).
    """
    info = base.info_dict()
    alpha = np.asarray(info.get("state_noise") or (0.0,) * 6, np.float64)
    if not np.any(alpha > 0):
        return None
    W, F = int(train_split.num_lags) + 1, int(train_split.xy.shape[-1])
    std = state_std(train_split)
    sigma = np.zeros((6, W, F))
    sigma[:, :, :6] = alpha[:, None, None] * std[None, None, :]
    coef = np.asarray(base.coef, np.float64)
    emap, start = np.zeros((6, W, F)), 0
    for m in linear.mixed_members(base.model):
        width = sum(w for _, w in linear.blocks(m, base.num_lags, base.num_controls))
        if m in NOISY_DESIGNS:
            cols, chans = state_columns(m, base.num_lags, base.num_controls)
            # column i of the block reads row t (i < 6) or row t − j (R_j, newest first) of the window
            rows = np.where(cols < 6, W - 1, W - 2 - (cols - (width - 6 * base.num_lags)) // 6)
            for h in np.flatnonzero(alpha > 0):
                emap[h, rows, chans] += coef[start + cols, h]
        start += width
    return sigma.reshape(6, -1).astype(np.float32), emap.reshape(6, -1).astype(np.float32)


def options(prepared, config: LinearConfig, choice: BaseChoice) -> list[Option]:
    """Every design of ``BASE_CANDIDATES`` plain, and each of :data:`NOISY_DESIGNS` under each α of the choice."""
    train = prepared.splits["train"]
    sigma = state_std(train)
    out = []
    for m in BASE_CANDIDATES:
        K = linear.model_lags(m, prepared, config)
        C = features.num_controls_of(int(train.xy.shape[-1]))
        G, B, _, n = linear.split_sums(prepared, m, K, "train", config.chunk_examples)
        val_sums = linear.split_sums(prepared, m, K, "val", config.chunk_examples)
        for alpha in (0.0,) + (tuple(choice.state_noise) if m in NOISY_DESIGNS else ()):
            Gn = G if alpha == 0 else with_state_noise(G, n, m, K, C, alpha * sigma)
            if config.ridge is None:
                coef, _ = linear.choose_ridge(Gn, B, n, val_sums, config)
            else:
                coef, _ = linear.solve_normal_equations(Gn, B, n, config.ridge, config.max_cond, config.rcond)
            out.append(Option(m, float(alpha), coef, linear.train_rms(*val_sums, coef)))
    return out


class Scorer:
    """J of the module docstring for assignments ``[6]`` of option indices, on the validation split."""

    def __init__(self, prepared, opts: list[Option], choice: BaseChoice, num_lags: int):
        val = prepared.splits["val"]
        self.opts, self.choice = opts, choice
        self.offset = _block_offsets(num_lags, features.num_controls_of(int(val.xy.shape[-1])))
        self.width = sum(w for _, w in linear.blocks(UNION, num_lags, features.num_controls_of(int(val.xy.shape[-1]))))
        rate = float(prepared.rate_hz)
        self.steps_at = [features.lags_for(h, rate) for h in choice.horizons_s]
        num_steps = max(self.steps_at)
        starts = features.rollout_starts(val.parts.length, val.num_lags, num_steps,
                                         features.lags_for(choice.start_stride_s, rate))
        if starts.shape[0] == 0:
            raise NoFreeRun(f"no validation part is long enough for a {max(choice.horizons_s):g} s rollout")
        self.s0, self.win0, self.y_next, self.true = stepping.logged_inputs(val, starts, num_steps)
        self.dt, self.num_lags, self.rate = float(val.parts.dt), num_lags, rate
        self.num_controls = features.num_controls_of(int(val.xy.shape[-1]))
        self._cache = {}

    def coef(self, assign) -> np.ndarray:
        """The union design's coefficients ``[D, 6]``: column c holds option ``assign[c]``'s, zero elsewhere."""
        coef = np.zeros((self.width, 6))
        for c, i in enumerate(assign):
            o = self.opts[i]
            start = self.offset[o.design]
            coef[start : start + o.coef.shape[0], c] = o.coef[:, c]
        return coef

    def free_run(self, assign) -> dict[str, np.ndarray]:
        """RMS over every validation rollout per horizon (a blown-up one counts with its error capped)."""
        key = tuple(int(i) for i in assign)
        if key not in self._cache:
            params = linear.LinearParams(coef=jnp.asarray(self.coef(assign), jnp.float32), model=UNION,
                                         num_lags=self.num_lags, rate_hz=self.rate, num_controls=self.num_controls)
            pred = stepping.free_run(linear.predict_window, params, self.s0, self.win0, self.y_next, self.dt)
            errs = stepping.state_errors(pred[:, self.steps_at], jnp.asarray(self.true[:, self.steps_at]))
            self._cache[key] = stepping.capped_rms({q: np.asarray(e, np.float64) for q, e in errs.items()})
        return self._cache[key]

    def one_step(self, assign) -> np.ndarray:
        return np.array([self.opts[i].val_rms[c] for c, i in enumerate(assign)])

    def score(self, assign, ref) -> float:
        w = self.choice.one_step_weight
        one = np.mean(np.log(self.one_step(assign) / np.maximum(self.one_step(ref), 1e-12)))
        roll_a, roll_r = self.free_run(assign), self.free_run(ref)
        roll = np.mean([np.log(np.maximum(roll_a[q], 1e-12) / np.maximum(roll_r[q], 1e-12)) for q in ERRORS])
        return float(w * one + (1.0 - w) * roll)


def _block_offsets(num_lags: int, num_controls: int) -> dict[str, int]:
    out, start = {}, 0
    for m in BASE_CANDIDATES:
        out[m] = start
        start += sum(w for _, w in linear.blocks(m, num_lags, num_controls))
    return out


def one_step_assignment(opts: list[Option]) -> list[int]:
    """Per component, the plain option with the lowest one-step validation RMS (ties: the earlier design)."""
    plain = [i for i, o in enumerate(opts) if o.noise == 0]
    return [plain[int(np.argmin([opts[i].val_rms[c] for i in plain]))] for c in range(6)]


def fit_free_run(prepared, config: LinearConfig | None = None, choice: BaseChoice | None = None):
    """The base of ``--base auto``: ``-> LinearParams`` (a mixed model; its info says what chose each component)."""
    config, choice = (config or LinearConfig()).validate(), (choice or BaseChoice()).validate()
    val = prepared.splits.get("val")
    if val is None or val.num_examples == 0:
        return linear.fit_mixed(prepared, BASE_CANDIDATES, config)  # nothing to choose on: fit_mixed's rule
    # chosen once per data set: every relu-net of a study shares it
    return pipeline.memoised(prepared, ("free-run base", config, choice), lambda: _choose_or_fall_back(
        prepared, config, choice))


def _choose_or_fall_back(prepared, config: LinearConfig, choice: BaseChoice) -> linear.LinearParams:
    try:
        return _choose(prepared, config, choice)
    except NoFreeRun as err:  # parts too short to score a free run: the one-step rule, and the base says why
        fitted = linear.fit_mixed(prepared, BASE_CANDIDATES, config)
        return dataclasses.replace(fitted, info=fitted.info + (("rule", f"one step only ({err})"),))


def _choose(prepared, config: LinearConfig, choice: BaseChoice) -> linear.LinearParams:
    opts = options(prepared, config, choice)
    num_lags = max(linear.model_lags(m, prepared, config) for m in BASE_CANDIDATES)
    scorer = Scorer(prepared, opts, choice, num_lags)
    ref = one_step_assignment(opts)
    assign, score = list(ref), 0.0
    for _ in range(choice.passes):
        changed = False
        for c in range(6):
            trial = {i: scorer.score(assign[:c] + [i] + assign[c + 1 :], ref) for i in range(len(opts))}
            best = min(trial, key=lambda i: (trial[i], i != assign[c]))  # ties keep the current option
            changed |= best != assign[c]
            assign[c], score = best, trial[best]
        if not changed:
            break
    return _as_params(prepared, config, opts, scorer, assign, ref, score)


def _as_params(prepared, config, opts, scorer: Scorer, assign, ref, score) -> linear.LinearParams:
    """The chosen options as one mixed model over the designs they use, with the scores that chose them."""
    members = tuple(m for m in BASE_CANDIDATES if any(opts[i].design == m for i in assign))
    widths = {m: opts[next(i for i, o in enumerate(opts) if o.design == m)].coef.shape[0] for m in members}
    start = dict(zip(members, np.cumsum([0] + [widths[m] for m in members])[:-1], strict=True))
    coef = np.zeros((sum(widths.values()), 6))
    for c, i in enumerate(assign):
        o = opts[i]
        coef[start[o.design] : start[o.design] + widths[o.design], c] = o.coef[:, c]
    model = members[0] if len(members) == 1 else linear.MIXED + "+".join(members)
    hs = [f"{h:g}" for h in scorer.choice.horizons_s]

    def free_run(a):
        e = scorer.free_run(a)
        return {q: {h: float(v) for h, v in zip(hs, e[q], strict=True)} for q in ERRORS}

    info = {"rule": "free run and one step (helijax.models.base_choice)",
            "components": tuple(opts[i].design for i in assign),
            "state_noise": tuple(opts[i].noise for i in assign),
            "val_rms": tuple(float(v) for v in scorer.one_step(assign)),
            "val_free_run": free_run(assign), "score": float(score),
            "one_step_choice": {"components": tuple(opts[i].design for i in ref),
                                "val_rms": tuple(float(v) for v in scorer.one_step(ref)),
                                "val_free_run": free_run(ref)},
            "options": tuple(o.name for o in opts)}
    K = linear.model_lags(members[-1], prepared, config)
    C = features.num_controls_of(int(prepared.splits["train"].xy.shape[-1]))
    return linear.LinearParams(coef=coef, model=model, num_lags=K, rate_hz=float(prepared.rate_hz),
                               info=tuple((k, _hashable(v)) for k, v in info.items()), num_controls=C)


def _hashable(value):
    if isinstance(value, dict):
        return tuple((k, _hashable(v)) for k, v in value.items())
    return value


def summary(base) -> dict:
    """What chose each component of a base, JSON-ready: ``{}`` for a base this module did not choose."""
    info = base.info_dict()
    if "one_step_choice" not in info:
        return {}

    def runs(pairs):
        return {q: dict(hs) for q, hs in pairs}

    ref = dict(info["one_step_choice"])
    return {"rule": info["rule"], "score": float(info["score"]), "components": list(info["components"]),
            "state_noise": [float(a) for a in info["state_noise"]], "val_rms": [float(v) for v in info["val_rms"]],
            "val_free_run": runs(info["val_free_run"]),
            "one_step_choice": {"components": list(ref["components"]), "val_rms": [float(v) for v in ref["val_rms"]],
                                "val_free_run": runs(ref["val_free_run"])}}
