"""The output layer of Eq. 7 in closed form: ridge regression on a fixed hidden layer (beyond the paper).

With W, B frozen at their exemplar initialisation (Section V-C), η(p) = wᵀ φ(Wᵀp + B) + b
is linear in (w, b), so the least-squares output layer of each head is the ridge solution

    (AᵀA + λ E D) [w; b] = Aᵀ r,      A = [φ(Wᵀp + B), 1]  over E training windows,

with r the head's residual target (f̃ minus the frozen base, Eq. 6) and D the identity
except a 0 for the bias (b is not shrunk). λ is relative to the mean of diag(AᵀA)/E,
so one grid serves every head and data set; it is chosen per head on a fixed validation
subsample. The normal equations are accumulated over chunks of windows (bf16 operands,
fp32 sums, six heads at once), so no activation matrix of the whole split is ever held.

This is block 2 of the descent started in closed form: training (:mod:`.relu_fit`) can
start from it, or stop at it where validation says nothing better is found.

Axis legend: H heads (6), E examples, D window width, N hidden units (N + 1 with the bias), L λ values.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from helijax import features
from helijax.models import pad_chunk, relu

CHUNK = 4096  # windows per accumulation call: [6, 4096, N] activations at a time


@dataclasses.dataclass(frozen=True)
class RidgeFit:
    """The chosen output layer and how it was chosen (per head)."""

    w: jnp.ndarray  # [H, N]
    b: jnp.ndarray  # [H]
    lam: np.ndarray  # [H] chosen relative ridge λ
    val_rms: np.ndarray  # [L, H] validation RMS of every λ on the subsample, in the network's target units
    lambdas: tuple  # the grid


def subsample(num: int, size: int, key) -> np.ndarray:
    """Sorted indices of ``min(size, num)`` distinct examples (a fixed subsample, drawn once from ``key``)."""
    if size >= num:
        return np.arange(num)
    return np.sort(np.asarray(jax.random.choice(key, num, (size,), replace=False)))


@functools.partial(jax.jit, static_argnames=("dtype",))
def _activation_chunk(heads, data, index_Cx2, valid, dtype: str):
    """``[φ(Wᵀp + B), 1]`` of a chunk in both layouts, ``A [H, C, M]`` and ``Aᵀ [H, M, C]`` (padding rows zeroed).

    Returned as two arrays so that the Gram matmul gets ``Aᵀ`` from memory: XLA folds
    an in-graph transpose into the dot and then picks a kernel 2.5x slower.
    """
    A_HxCxM = _activations(heads, data, index_Cx2, dtype)
    keep_C = (jnp.arange(index_Cx2.shape[0]) < valid).astype(A_HxCxM.dtype)
    A_HxCxM = A_HxCxM * keep_C[None, :, None]
    return A_HxCxM, jnp.swapaxes(A_HxCxM, 1, 2)


@jax.jit
def _gram_chunk(A_HxCxM, AT_HxMxC, residual_CxH):
    """This chunk's AᵀA ``[H, M, M]`` and Aᵀr ``[H, M]`` (fp32 sums of the chunk's operand dtype)."""
    G = jnp.einsum("hmc,hcn->hmn", AT_HxMxC, A_HxCxM, preferred_element_type=jnp.float32)
    c = jnp.einsum("hmc,ch->hm", AT_HxMxC, residual_CxH.astype(A_HxCxM.dtype), preferred_element_type=jnp.float32)
    return G, c


def _activations(heads, data, index_Cx2, dtype: str):
    """``[φ(Wᵀp + B), 1]`` of every head on these windows, as the network sees them: ``[H, C, N+1]``."""
    p = features.flat_window(data.xy, index_Cx2, data.num_lags)
    x = ((p - data.mean_D) * data.inv_std_D).astype(dtype)
    a = relu.phi(relu.preactivation_shared(heads["W"].astype(dtype), heads["B"], x)).astype(dtype)
    ones = jnp.ones(a.shape[:2] + (1,), dtype)
    return jnp.concatenate([a, ones], axis=-1)


def normal_equations(heads, data, rows: np.ndarray, dtype: str = "bfloat16", chunk: int = CHUNK):
    """AᵀA / E and Aᵀr / E over the examples ``rows`` of ``data`` (see the module docstring)."""
    index, residual = np.asarray(data.index)[rows], np.asarray(data.residual)[rows]
    G, c = 0.0, 0.0
    for s in range(0, rows.shape[0], chunk):
        idx, _ = pad_chunk(index[s : s + chunk], chunk)
        res, _ = pad_chunk(residual[s : s + chunk], chunk)
        A, AT = _activation_chunk(heads, data, idx, min(chunk, rows.shape[0] - s), dtype)
        dG, dc = _gram_chunk(A, AT, res)
        G, c = G + dG, c + dc
    return G / rows.shape[0], c / rows.shape[0]


@jax.jit
def solve(G_HxMxM, c_HxM, lam):
    """The ridge output layers ``[H, N+1]`` for one relative λ (the bias column, the last, is not shrunk)."""
    M = G_HxMxM.shape[-1]
    scale_H = jnp.mean(jnp.diagonal(G_HxMxM, axis1=1, axis2=2)[:, :-1], axis=-1)
    shrink_M = jnp.ones(M).at[-1].set(0.0)
    # a tiny floor on the bias too, so that a head with λ = 0 and dead units still factorises
    reg_HxM = lam * scale_H[:, None] * shrink_M[None] + 1e-7 * scale_H[:, None]
    L = jnp.linalg.cholesky(G_HxMxM + jax.vmap(jnp.diag)(reg_HxM))
    return jax.vmap(lambda L_, c_: jax.scipy.linalg.cho_solve((L_, True), c_))(L, c_HxM)


@functools.partial(jax.jit, static_argnames=("dtype",))
def _val_sq_chunk(heads, data, index_Cx2, residual_CxH, valid, wb_LxHxM, dtype: str):
    A_HxCxM = _activations(heads, data, index_Cx2, dtype).astype(jnp.float32)
    pred_LxHxC = jnp.einsum("hcm,lhm->lhc", A_HxCxM, wb_LxHxM)
    keep_C = jnp.arange(index_Cx2.shape[0]) < valid
    err = jnp.where(keep_C[None, None], pred_LxHxC - residual_CxH.T[None], 0.0)
    return jnp.sum(err**2, axis=-1)


def validation_rms(heads, data, rows: np.ndarray, wb_LxHxM, dtype: str = "bfloat16", chunk: int = CHUNK):
    """RMS of every candidate output layer on the examples ``rows`` of ``data``: ``[L, H]`` (target units)."""
    index, residual = np.asarray(data.index)[rows], np.asarray(data.residual)[rows]
    sq = 0.0
    for s in range(0, rows.shape[0], chunk):
        idx, _ = pad_chunk(index[s : s + chunk], chunk)
        res, _ = pad_chunk(residual[s : s + chunk], chunk)
        sq = sq + _val_sq_chunk(heads, data, idx, res, min(chunk, rows.shape[0] - s), wb_LxHxM, dtype)
    return np.sqrt(np.asarray(sq) / rows.shape[0])


def fit_output_layer(heads, data, val, lambdas, train_rows, val_rows, dtype: str = "bfloat16") -> RidgeFit:
    """Per head, the ridge output layer of the λ in ``lambdas`` with the lowest RMS on ``val_rows`` of ``val``.

    ``heads`` hold W, B (their w, b are ignored); ``data``/``val`` are relu-net's
    :class:`~helijax.training.relu_step.TrainData`. Without validation the smallest λ is taken.
    """
    G, c = normal_equations(heads, data, train_rows, dtype)
    wb_LxHxM = jnp.stack([solve(G, c, float(lam)) for lam in lambdas])
    if val is None or val_rows.shape[0] == 0:
        pick_H = np.zeros(G.shape[0], int)
        rms_LxH = np.full((len(lambdas), G.shape[0]), np.nan)
    else:
        rms_LxH = validation_rms(heads, val, val_rows, wb_LxHxM, dtype)
        pick_H = np.argmin(np.where(np.isfinite(rms_LxH), rms_LxH, np.inf), axis=0)
    wb_HxM = wb_LxHxM[pick_H, np.arange(G.shape[0])]
    wb_HxM = jnp.where(jnp.all(jnp.isfinite(wb_HxM), axis=-1, keepdims=True), wb_HxM, 0.0)  # unsolvable: η = 0
    return RidgeFit(w=wb_HxM[:, :-1], b=wb_HxM[:, -1], lam=np.asarray(lambdas, float)[pick_H], val_rms=rms_LxH,
                    lambdas=tuple(float(v) for v in lambdas))


def nested_fit(heads, data, val, unit_counts, lambdas, train_rows, val_rows, dtype: str = "bfloat16") -> dict:
    """Ridge output layers of the first ``n`` hidden units, for every ``n`` of ``unit_counts`` and λ of ``lambdas``.

    Exemplar units are drawn independently, so the first ``n`` of N are an exemplar
    layer of ``n`` units: one set of normal equations at the full N serves every
    ``n`` (its leading block). ``-> {"wb": [K, L, H, N+1] (zero beyond unit n),
    "val_rms": [K, L, H] on ``val_rows`` of ``val`` (target units), "power": [H, N]}``
    with K = len(unit_counts), L = len(lambdas); ``power`` is diag(AᵀA)/E, each unit's
    mean squared activation (λ times its mean over a layer's units is the ridge's penalty on |w|²).
    """
    G, c = normal_equations(heads, data, train_rows, dtype)
    num_heads, M = c.shape
    wb = []
    for n in unit_counts:
        keep = np.concatenate([np.arange(n), [M - 1]])
        G_n, c_n = G[:, keep][:, :, keep], c[:, keep]
        for lam in lambdas:
            wb_n = solve(G_n, c_n, float(lam))
            wb.append(jnp.zeros((num_heads, M), jnp.float32).at[:, keep].set(wb_n))
    wb_CxHxM = jnp.stack(wb)
    rms = validation_rms(heads, val, val_rows, wb_CxHxM, dtype)
    K, L = len(unit_counts), len(lambdas)
    return {"wb": wb_CxHxM.reshape(K, L, num_heads, M), "val_rms": np.asarray(rms).reshape(K, L, num_heads),
            "power": np.asarray(jnp.diagonal(G, axis1=1, axis2=2)[:, :-1])}
