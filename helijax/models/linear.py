"""Closed-form baselines of Section III, and the extended Linear Lag of Section V-E.

Every model here is ``f = φ(p_t) C``: a fixed design map φ of the window of
per-sample features (``[E, W, F]``, oldest row first, row W − 1 is time t)
and a coefficient matrix ``C [D, 6]`` fitted by least squares (Eq. 2), all six
components in one multi-right-hand-side solve.

  linear-accel       Eq. 3   f = P x_t + Q y_t
  linear-lag         Eq. 4   f = P x_t + Σ_{i=0..K} Q_i y_{t−i}
  quadratic-lag      Eq. 5   f = P β(x_t) + Σ_{i=0..K} Q_i β(y_{t−i})
  linear-lag-states  V-E     Eq. 4 + Σ_{j=1..K} R_j [v ω]_{t−j}

Design columns are laid out block by block (:func:`blocks`): lag blocks are
*newest first*, so block ``Q_i`` multiplies ``y_{t−i}``. β (Eq. 5) is applied
to ``[v ω]`` and to the controls; the constant of x is kept once, since
β(1) = [1, 1, 0] would repeat the bias column.

With ``y = [u u̇]`` and u̇ a backward difference (features.py), u̇_{t−i} for
i < K is exactly (u_{t−i} − u_{t−i−1}) / dt: lag designs built from real
windows are rank-deficient by 4K. The fit detects this from the conditioning
of the scaled normal equations and returns the minimum-norm solution; the
predictions are unaffected, but the individual Q_i are then not unique.

Axis legend: E examples, W window rows (K + 1), K lags, F = 7 + 2 C features per
row (C controls), D design columns.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from helijax import features
from helijax.configs import LinearConfig
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import ModelSpec, pad_chunk, predict_split, require_arrays

VW = slice(0, 6)  # [v ω] inside a per-sample row
ONE = 6  # the constant 1 of x
Y = slice(features.X_SIZE, None)  # y = [u u̇], the rest of the row


@dataclasses.dataclass(frozen=True)
class LinearParams:
    """Fitted coefficients ``coef [D, 6]`` (f = φ(p_t) coef) and static metadata."""

    coef: np.ndarray  # [D, 6] float64 (float32 inside relu-net / relu-deep)
    model: str  # one of DESIGNS
    num_lags: int  # K the design reads (window rows K + 1); 0 for linear-accel
    rate_hz: float  # sample rate the model was fitted at, Hz
    info: tuple = ()  # ((key, value), ...) fit diagnostics, hashable so params stay a jit-friendly pytree
    num_controls: int = 4  # C, control channels of the data it was fitted on

    def info_dict(self) -> dict:
        return dict(self.info)


jax.tree_util.register_dataclass(
    LinearParams, data_fields=["coef"], meta_fields=["model", "num_lags", "rate_hz", "info", "num_controls"]
)


# ---------------------------------------------------------------- design maps


def _newest_first(a_EWk):
    """Flatten a window's rows newest first: block i of the result is row t − i."""
    return a_EWk[:, ::-1].reshape(a_EWk.shape[0], -1)


def design_linear_accel(win_ExWxF):
    """Eq. 3 regressors ``[x_t, y_t]`` (F columns; x_t carries the constant)."""
    return win_ExWxF[:, -1, :]


def design_linear_lag(win_ExWxF):
    """Eq. 4 regressors ``[x_t, y_t, y_{t−1}, …, y_{t−K}]`` (7 + 2 C (K + 1) columns)."""
    return jnp.concatenate([win_ExWxF[:, -1, : features.X_SIZE], _newest_first(win_ExWxF[:, :, Y])], axis=-1)


def design_quadratic_lag(win_ExWxF):
    """Eq. 5 regressors ``[1, β([v ω]_t), β(y_t), …, β(y_{t−K})]`` (19 + 6 C (K + 1) columns)."""
    x_t = win_ExWxF[:, -1]
    return jnp.concatenate(
        [x_t[:, ONE : ONE + 1], features.beta(x_t[:, VW]), _newest_first(features.beta(win_ExWxF[:, :, Y]))], axis=-1
    )


def design_linear_lag_states(win_ExWxF):
    """Extended Linear Lag (Section V-E): Eq. 4 plus ``[v ω]_{t−1}, …, [v ω]_{t−K}`` (+6 K columns)."""
    past_vw = win_ExWxF[:, :-1, VW]  # rows t−K … t−1
    return jnp.concatenate([design_linear_lag(win_ExWxF), _newest_first(past_vw)], axis=-1)


DESIGNS = {
    "linear-accel": design_linear_accel,
    "linear-lag": design_linear_lag,
    "quadratic-lag": design_quadratic_lag,
    "linear-lag-states": design_linear_lag_states,
}


MIXED = "mixed:"  # a per-component choice of closed-form models: "mixed:quadratic-lag+linear-lag-states"


def mixed_members(model: str) -> tuple[str, ...]:
    """The closed-form models a mixed base concatenates (one model: itself)."""
    return tuple(model[len(MIXED):].split("+")) if model.startswith(MIXED) else (model,)


def design(model: str, win_ExWxF):
    """φ(p_t) of ``model``; a mixed model concatenates its members' designs (each component reads only its own)."""
    return jnp.concatenate([DESIGNS[m](win_ExWxF) for m in mixed_members(model)], axis=-1)


def blocks(model: str, num_lags: int, num_controls: int = 4) -> tuple[tuple[str, int], ...]:
    """Design column blocks ``(name, width)`` in order: P, then Q_0 … Q_K (and R_1 … R_K)."""
    if model.startswith(MIXED):
        return tuple((f"{m}/{name}", w) for m in mixed_members(model) for name, w in blocks(m, num_lags, num_controls))
    K, y = num_lags, features.y_size(num_controls)
    if model == "linear-accel":
        return (("P", features.X_SIZE), ("Q_0", y))
    if model == "quadratic-lag":
        return (("P", 1 + 3 * 6),) + tuple((f"Q_{i}", 3 * y) for i in range(K + 1))
    lag = (("P", features.X_SIZE),) + tuple((f"Q_{i}", y) for i in range(K + 1))
    if model == "linear-lag":
        return lag
    if model == "linear-lag-states":
        return lag + tuple((f"R_{j}", 6) for j in range(1, K + 1))
    raise HelijaxError(f"unknown closed-form model '{model}' (known: {', '.join(DESIGNS)})")


def coefficient_blocks(params: LinearParams) -> dict[str, np.ndarray]:
    """The paper's matrices by name, each ``[6, width]`` (e.g. ``Q_i`` multiplies y_{t−i} or β(y_{t−i}))."""
    out, start = {}, 0
    for name, width in blocks(params.model, params.num_lags, params.num_controls):
        out[name] = np.asarray(params.coef[start : start + width]).T
        start += width
    return out


def predict_window(params: LinearParams, win_ExWxF):
    """``f = φ(p_t) C`` on windows ``[E, W, F]`` (W ≥ K + 1; the trailing K + 1 rows are used) -> ``[E, 6]``."""
    need = params.num_lags + 1
    if win_ExWxF.shape[1] < need:
        raise ValueError(f"{params.model} needs windows of {need} samples, got {win_ExWxF.shape[1]}")
    phi = design(params.model, win_ExWxF[:, win_ExWxF.shape[1] - need :])
    return phi @ jnp.asarray(params.coef).astype(phi.dtype)


# ---------------------------------------------------------------- fitting


def _design_and_targets(model, num_lags, xy_PxTxF, f_PxTx6, index_Cx2, split_lags):
    win = features.window(xy_PxTxF, index_Cx2, split_lags)[:, split_lags - num_lags :]
    return DESIGNS[model](win), features.at_index(f_PxTx6, index_Cx2)


_design_and_targets_jit = jax.jit(_design_and_targets, static_argnums=(0, 1, 5))


def normal_equations(model: str, num_lags: int, split, chunk: int = 8192):
    """Accumulate ``XᵀX [D, D]``, ``XᵀY [D, 6]``, ``YᵀY`` diagonal ``[6]`` in float64 over chunks.

    Design rows are built by jit in float32 chunk by chunk (X never exists
    whole), then accumulated in float64 so 300 000 rows lose no precision.
    Returns ``(G, B, yy, n)``.
    """
    index = np.asarray(split.index)
    n = index.shape[0]
    if n == 0:
        raise HelijaxError(f"no training examples with a window of {num_lags + 1} samples: the split has "
                           f"{split.parts.num_parts} parts (longest {int(max(split.parts.length, default=0))} "
                           "samples); a data set of very few parts leaves the training split empty")
    chunk = min(chunk, n)
    G = B = yy = None
    for start in range(0, n, chunk):
        idx, m = pad_chunk(index[start : start + chunk], chunk)
        X, Yc = _design_and_targets_jit(model, num_lags, split.xy, split.f, idx, split.num_lags)
        X, Yc = np.asarray(X, np.float64)[:m], np.asarray(Yc, np.float64)[:m]
        if G is None:
            G, B, yy = np.zeros((X.shape[1],) * 2), np.zeros((X.shape[1], Yc.shape[1])), np.zeros(Yc.shape[1])
        G += X.T @ X
        B += X.T @ Yc
        yy += np.sum(Yc * Yc, axis=0)
    return G, B, yy, n


def scaled_spectrum(G, n):
    """The eigenvalues of ``XᵀX / n`` with columns scaled to unit RMS (see :func:`solve_normal_equations`)."""
    scale = np.sqrt(np.diag(G) / n)
    scale = np.where(scale > 0, scale, 1.0)
    return np.linalg.eigvalsh(G / n / np.outer(scale, scale))


def solve_normal_equations(G, B, n, ridge=0.0, max_cond=1e10, rcond=1e-10, spectrum=None):
    """Least-squares coefficients from ``XᵀX``, ``XᵀY`` (float64) -> ``(C [D, 6], info)``.

    Columns are scaled to unit RMS first (the bias, velocities and squared
    control rates differ by orders of magnitude). Cholesky when the scaled
    system is well conditioned; otherwise lstsq with an explicit cut-off,
    i.e. the minimum-norm solution — never a silent default ``rcond``.
    ``spectrum``: :func:`scaled_spectrum` of ``G`` when already known; a ridge
    shifts every eigenvalue by itself, so a grid of ridges needs one eigensolve.
    """
    scale = np.sqrt(np.diag(G) / n)
    scale = np.where(scale > 0, scale, 1.0)  # an all-zero column gets coefficient 0 via the fallback
    Gs = G / n / np.outer(scale, scale) + ridge * np.eye(G.shape[0])
    Bs = B / n / scale[:, None]
    eig = np.linalg.eigvalsh(Gs) if spectrum is None else np.asarray(spectrum) + ridge
    cond = float(eig[-1] / eig[0]) if eig[0] > 0 else float("inf")
    solver, Cs = "cholesky", None
    if cond <= max_cond:
        try:
            Cs = scipy.linalg.cho_solve(scipy.linalg.cho_factor(Gs), Bs)
        except np.linalg.LinAlgError:
            Cs = None
    if Cs is None:
        solver = "lstsq"
        Cs, _, _, _ = scipy.linalg.lstsq(Gs, Bs, cond=rcond, lapack_driver="gelsd")
    rank = int(np.sum(eig > rcond * eig[-1]))
    info = {"solver": solver, "cond": min(cond, 1e300), "rank": rank, "columns": int(G.shape[0])}
    return Cs / scale[:, None], info


def train_rms(G, B, yy, n, C) -> np.ndarray:
    """Per-component RMS of ``X C`` against Y from the accumulated sums (no second pass over the data)."""
    sse = yy - 2.0 * np.sum(C * B, axis=0) + np.sum(C * (G @ C), axis=0)
    return np.sqrt(np.maximum(sse, 0.0) / n)


def model_lags(model: str, prepared, config: LinearConfig) -> int:
    """K the design reads: 0 for Eq. 3, else H · rate from the config (or the data's horizon)."""
    if model == "linear-accel":
        return 0
    if config.horizon_s is None:
        return prepared.num_lags
    try:
        k = features.lags_for(config.horizon_s, prepared.rate_hz)
    except ValueError as e:
        raise HelijaxError(str(e)) from None
    if k > prepared.num_lags:
        raise HelijaxError(f"horizon {config.horizon_s} s exceeds the data's window of {prepared.horizon_s} s")
    return k


def fit(prepared, config: LinearConfig | None = None, *, model: str) -> LinearParams:
    """Least-squares fit (Eq. 2) of ``model`` on ``prepared.splits["train"]``.

    With ``config.ridge`` None the ridge is chosen per component on the
    validation split (:func:`choose_ridge`); labels of the test split are never used.
    """
    config = (config or LinearConfig()).validate()
    train, val = prepared.splits["train"], prepared.splits.get("val")
    return pipeline.memoised(prepared, (model, config), lambda: _fit(prepared, config, model, train, val))


def split_sums(prepared, model: str, num_lags: int, split_name: str, chunk: int = 8192):
    """:func:`normal_equations` of ``prepared.splits[split_name]``, built once per data set (``Prepared.fits``)."""
    build = lambda: normal_equations(model, num_lags, prepared.splits[split_name], chunk)  # noqa: E731
    return pipeline.memoised(prepared, ("sums", model, num_lags, split_name, chunk), build, (split_name,))


def _fit(prepared, config: LinearConfig, model: str, train, val) -> LinearParams:
    t0 = time.perf_counter()
    K = model_lags(model, prepared, config)
    G, B, yy, n = split_sums(prepared, model, K, "train", config.chunk_examples)
    if config.ridge is None and val is not None and val.num_examples > 0:
        C, info = choose_ridge(G, B, n, split_sums(prepared, model, K, "val", config.chunk_examples), config)
    else:
        ridge = 0.0 if config.ridge is None else config.ridge
        C, info = solve_normal_equations(G, B, n, ridge, config.max_cond, config.rcond)
        info["ridge"] = (float(ridge),) * C.shape[1]
    info.update(
        n_examples=int(n),
        horizon_s=K / prepared.rate_hz,
        fit_s=round(time.perf_counter() - t0, 3),
        train_rms=tuple(float(r) for r in train_rms(G, B, yy, n, C)),
    )
    return LinearParams(coef=C, model=model, num_lags=K, rate_hz=float(prepared.rate_hz), info=tuple(info.items()),
                        num_controls=features.num_controls_of(int(train.xy.shape[-1])))


def fit_mixed(prepared, candidates, config: LinearConfig | None = None) -> LinearParams:
    """Per component, the closed-form model of ``candidates`` with the lowest validation RMS, as one model.

    The six components are independent sub-problems, so each keeps the fit of
    its best candidate; the result predicts exactly what that candidate predicts
    for it (its coefficient column is zero outside the candidate's block). With
    one candidate, or no validation split, or one winner for all, it is that plain model.
    """
    fits = {m: fit(prepared, config, model=m) for m in candidates}
    val = prepared.splits.get("val")
    if len(fits) == 1 or val is None or val.num_examples == 0:
        return fits[candidates[0]]
    target = np.asarray(features.at_index(val.f, val.index))
    rms_MxF = np.stack([np.sqrt(np.mean((predict_split(predict_window, p, val) - target) ** 2, axis=0))
                        for p in fits.values()])
    pick_F = [candidates[i] for i in np.argmin(rms_MxF, axis=0)]  # ties: the earlier candidate
    members = tuple(m for m in candidates if m in pick_F)
    if len(members) == 1:
        return fits[members[0]]
    width = {m: fits[m].coef.shape[0] for m in members}
    coef = np.zeros((sum(width.values()), 6))
    start = dict(zip(members, np.cumsum([0] + [width[m] for m in members])[:-1], strict=True))
    for f, m in enumerate(pick_F):
        coef[start[m] : start[m] + width[m], f] = fits[m].coef[:, f]
    first = fits[members[0]]
    info = {"components": tuple(pick_F), "val_rms_by_candidate": {m: tuple(float(x) for x in r)
                                                                  for m, r in zip(candidates, rms_MxF, strict=True)},
            "members": {m: fits[m].info for m in members}}
    return LinearParams(coef=coef, model=MIXED + "+".join(members), num_lags=first.num_lags, rate_hz=first.rate_hz,
                        info=tuple((k, _hashable_info(v)) for k, v in info.items()), num_controls=first.num_controls)


def _hashable_info(value):
    if isinstance(value, dict):
        return tuple((k, _hashable_info(v)) for k, v in value.items())
    return value


def choose_ridge(G, B, n, val_sums, config: LinearConfig):
    """Per component, the ridge of ``config.ridge_grid`` with the lowest validation RMS: ``-> (C, info)``.

    The validation error of any coefficients follows from the validation sums
    (``XᵀX``, ``XᵀY``, ``YᵀY``) without another pass over the data, so the whole grid
    costs one solve per value. Ties go to the smaller ridge (0 first: the paper's fit).
    """
    Gv, Bv, yyv, nv = val_sums
    spectrum = scaled_spectrum(G, n)
    fits = [solve_normal_equations(G, B, n, r, config.max_cond, config.rcond, spectrum) for r in config.ridge_grid]
    val_rms_RxF = np.stack([train_rms(Gv, Bv, yyv, nv, C) for C, _ in fits])
    pick_F = np.argmin(val_rms_RxF, axis=0)  # argmin keeps the first (smallest ridge) of equal values
    C = np.stack([fits[r][0][:, f] for f, r in enumerate(pick_F)], axis=1)
    info = dict(fits[0][1])
    info.update(ridge=tuple(float(config.ridge_grid[r]) for r in pick_F), ridge_grid=tuple(config.ridge_grid),
                val_rms_by_ridge=tuple(tuple(float(x) for x in row) for row in val_rms_RxF),
                solvers=tuple(fits[r][1]["solver"] for r in pick_F))
    return C, info


# ---------------------------------------------------------------- parameters as arrays


def to_arrays(params: LinearParams) -> tuple[dict, dict]:
    """``coef`` and the metadata that rebuilds the design (model, K, rate, C, block layout, fit info)."""
    return {"coef": np.asarray(params.coef)}, describe(params)


def describe(params: LinearParams) -> dict:
    return {"model": params.model, "num_lags": int(params.num_lags), "rate_hz": float(params.rate_hz),
            "num_controls": int(params.num_controls),
            "blocks": [list(b) for b in blocks(params.model, params.num_lags, params.num_controls)],
            "info": params.info_dict()}


def from_arrays(arrays: dict, description: dict, prefix: str = "") -> LinearParams:
    """Inverse of :func:`to_arrays` (``prefix`` for a base model stored inside another's arrays)."""
    require_arrays(arrays, [prefix + "coef"], description.get("model", "linear"))
    try:
        model, K = description["model"], int(description["num_lags"])
        C, rate = int(description.get("num_controls", 4)), float(description["rate_hz"])
    except (KeyError, TypeError, ValueError) as e:
        raise HelijaxError(f"saved linear model description lacks or mistypes {e}") from None
    if not all(m in DESIGNS for m in mixed_members(model)):
        raise HelijaxError(f"saved linear model is of unknown kind {model!r}")
    coef = arrays[prefix + "coef"]
    width = sum(w for _, w in blocks(model, K, C))
    if coef.shape != (width, 6):
        raise HelijaxError(f"coefficients have shape {coef.shape}, but {model} with K = {K} lags and "
                           f"{C} controls needs {(width, 6)} (does the horizon match the parameters?)")
    info = tuple((k, _hashable(v)) for k, v in description.get("info", {}).items())
    return LinearParams(coef=coef, model=model, num_lags=K, rate_hz=rate, info=info, num_controls=C)


def _hashable(value):
    """JSON lists back to (nested) tuples: the fit info is static pytree metadata, so it must hash."""
    return tuple(_hashable(v) for v in value) if isinstance(value, list) else value


# ---------------------------------------------------------------- registry entries


def _spec(model: str, description: str, **look) -> ModelSpec:
    return ModelSpec(
        name=model,
        description=description,
        predict_window=predict_window,
        to_arrays=to_arrays,
        from_arrays=from_arrays,
        num_lags=lambda params: params.num_lags,
        num_controls=lambda params: params.num_controls,
        config_class=LinearConfig,
        **look,
    )


# colours: Okabe-Ito (colour-blind safe); Linear Accel blue as in the paper's Fig. 5
LINEAR_ACCEL = _spec("linear-accel", "Linear Acceleration, Eq. 3: f = P x_t + Q y_t",
                     title="Linear Acceleration (Eq. 3)", label="Linear Accel", colour="#0072B2", marker="o")
LINEAR_LAG = _spec("linear-lag", "Linear Lag, Eq. 4: f = P x_t + sum_i Q_i y_{t-i}",
                   title="Linear Lag (Eq. 4)", label="Linear Lag", colour="#E69F00", marker="s")
QUADRATIC_LAG = _spec("quadratic-lag", "Quadratic Lag, Eq. 5: f = P beta(x_t) + sum_i Q_i beta(y_{t-i})",
                      title="Quadratic Lag (Eq. 5)", label="Quadratic Lag", colour="#009E73", marker="^")
LINEAR_LAG_STATES = _spec("linear-lag-states", "Extended Linear Lag (V-E): Eq. 4 plus past states [v w]",
                          title="Linear Lag + past states (ablation)", label="Linear Lag + states",
                          colour="#CC79A7", marker="D")
