"""relu-net's heads compressed for the controller: dead units dropped, always-on units folded, a low-rank first layer.

A predicted sample of relu-net (Eq. 6–8) streams the six heads' first layer W
``[6, D, N]`` (D = 390, N = 2500: 23 MB in fp32) once forward and once in the
reverse pass, which is what keeps its MPC step far from real time. The windows
it reads are smooth, mixed-unit signals: on the training data they span few
directions, so Wᵀp is close to a low-rank map of p there. Three reductions,
each judged on data:

1. a unit that is never active on the training windows (W_nᵀp + B_n ≤ 0 on all
   of them; Eq. 7's φ keeps it at 0), or whose output weight is 0, is dropped;
2. a unit active on every training window is linear in p there, so its
   w_n (W_nᵀp + B_n) is folded into one linear term c_hᵀp per head;
3. the kept units' first layer, all heads fused, is replaced by its best rank-R
   map *on the data*: with Σ = E[p pᵀ] over the training windows (uncentred, the
   window's constant column is in it) and Σ = V Λ Vᵀ, the truncated SVD of
   G = Λ^½ Vᵀ W C (C = diag(|w_n| / σ_h), each unit weighted by how much its
   pre-activation moves its head's f relative to that head's error σ_h) gives
   the rank-R map minimising the weighted mean squared pre-activation error over
   the training windows (reduced-rank regression). It factors as z = Pᵀp with
   P ``[D, R]`` shared by the heads, then ``a = Vᵀz + B`` with V ``[R, M]``.

The compressed η of Eq. 7 is then::

    η(p) = w ⊙ φ(Vᵀ Pᵀ p + B) summed per head + cᵀ p + b

a plain pytree (:func:`compress`), evaluated by :func:`predict_window` with the
same signature as :func:`helijax.models.relu.predict_window`. The rank is chosen
on the *validation* split (:func:`choose`): the smallest R of a grid whose
validation one-step RMS is within a tolerance of the uncompressed model's on
every component (``configs.ReluCompressConfig``).

Compressed params::

    {"base": <the relu-net's base, unchanged>,
     "P": [D, R],  "V": [R, H·N'],  "B": [H·N'],   N' = most units any head keeps (padding units are inert)
     "w": [H, N'], "c": [D, H],     "b": [H]}

Axis legend: H heads (6), E examples, D flat window width, N units per head,
N' kept units per head (padded), M = H · N', R rank.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from helijax import features
from helijax.configs import ReluCompressConfig
from helijax.errors import HelijaxError
from helijax.models import linear, one_step_rms, relu

# ----------------------------------------------------------------------------- the compressed η (Eq. 7)


def eta(cparams, p_ExD):
    """η of all six heads from the compressed layers: ``[E, D] -> [E, H]`` (fp32, or the dtype of V with fp32
    accumulation)."""
    w_HxN = cparams["w"]
    z_ExR = jnp.dot(p_ExD, cparams["P"])
    a_ExM = jnp.dot(z_ExR.astype(cparams["V"].dtype), cparams["V"], preferred_element_type=jnp.float32)
    a_ExHxN = (a_ExM + cparams["B"]).reshape(p_ExD.shape[0], *w_HxN.shape)
    return jnp.einsum("ehn,hn->eh", relu.phi(a_ExHxN), w_HxN) + jnp.dot(p_ExD, cparams["c"]) + cparams["b"]


def predict_window(cparams, win_ExWxF):
    """f of Eq. 6 from compressed heads on windows ``[E, W, F]``: the base + :func:`eta`, ``-> [E, 6]``."""
    p_ExD = win_ExWxF.reshape(win_ExWxF.shape[0], -1)
    return linear.predict_window(cparams["base"], win_ExWxF) + eta(cparams, p_ExD)


def is_compressed(params) -> bool:
    """Whether ``params`` is a compressed relu-net pytree (:func:`compress`)."""
    return isinstance(params, dict) and "P" in params and "V" in params


def rank(cparams) -> int:
    return int(cparams["P"].shape[1])


def kept_units(cparams) -> int:
    """Units with a non-zero output weight, over all heads (padding excluded)."""
    return int(np.count_nonzero(np.asarray(cparams["w"])))


# ----------------------------------------------------------------------------- building it


@dataclasses.dataclass(frozen=True)
class Factors:
    """The full data-weighted factorisation of the kept units (before truncation), ordered by singular value."""

    P_DxK: np.ndarray  # float64, z = Pᵀ p
    V_KxM: np.ndarray  # float64, the kept units' pre-activations = Vᵀ z + B (before truncation: exact on span Σ)
    B_M: np.ndarray  # [M] biases of the kept units (padding: −1, so inert)
    w_HxN: np.ndarray  # [H, N'] output weights (padding: 0)
    c_DxH: np.ndarray  # linear term of the folded always-on units
    b_H: np.ndarray  # [H] output biases plus the folded units' w_n B_n
    singular_values: np.ndarray  # [K] of the weighted, whitened G


def second_moment(split, chunk: int = 16384) -> np.ndarray:
    """Σ = E[p pᵀ] over the flat windows of ``split`` (uncentred), float64: ``[D, D]``."""
    index = np.asarray(split.index)
    if index.shape[0] == 0:
        raise HelijaxError("relu-net compression needs training windows (the split is empty)")
    acc = None
    for s in range(0, index.shape[0], chunk):
        p = np.asarray(features.flat_window(split.xy, index[s : s + chunk], split.num_lags), np.float64)
        acc = p.T @ p if acc is None else acc + p.T @ p
    return acc / index.shape[0]


def factorise(heads, activity_HxN, sigma_DxD, scale_H=None, fold_always_on: bool = True,
              eigen_floor: float = 1e-12) -> Factors:
    """The kept units' first layer as ``z = Pᵀp``, ``a = Vᵀz + B``, ordered so that truncating to the first R
    rows of V is the best weighted rank-R map on data with second moment ``sigma_DxD`` (module docstring).

    ``activity_HxN``: fraction of training windows each unit is active on
    (:func:`helijax.models.relu.unit_activity_on_split`). ``scale_H``: each head's
    error scale σ_h (its training one-step RMS; 1 when None). Directions of Σ
    with eigenvalue below ``eigen_floor`` × the largest carry no data and are left out.
    """
    W = np.asarray(heads["W"], np.float64)
    H, D, N = W.shape
    B, w, b = (np.asarray(heads[k], np.float64) for k in ("B", "w", "b"))
    act = np.asarray(activity_HxN, np.float64)
    scale = np.ones(H) if scale_H is None else np.asarray(scale_H, np.float64)
    on = (act >= 1.0) & fold_always_on & (w != 0)
    keep = (act > 0.0) & (w != 0) & ~on
    # the folded always-on units: w_n (W_nᵀ p + B_n), exact on every training window
    c_DxH = np.einsum("hdn,hn->dh", W, np.where(on, w, 0.0))
    b_H = b + np.sum(np.where(on, w * B, 0.0), axis=1)
    width = max(int(keep.sum(axis=1).max()), 1)
    Wk = np.zeros((H, D, width))
    Bk = np.full((H, width), -1.0)  # padding: no pre-activation, bias −1, so φ = 0 and it never acts
    wk = np.zeros((H, width))
    for h in range(H):
        idx = np.flatnonzero(keep[h])
        Wk[h, :, : idx.size], Bk[h, : idx.size], wk[h, : idx.size] = W[h][:, idx], B[h, idx], w[h, idx]
    W_DxM = np.transpose(Wk, (1, 0, 2)).reshape(D, H * width)
    col = (np.abs(wk) / scale[:, None]).reshape(-1)  # padding columns are 0 and stay 0
    lam, vec = np.linalg.eigh(np.asarray(sigma_DxD, np.float64))
    live = lam > eigen_floor * max(lam.max(), 1e-300)
    lam, vec = lam[live], vec[:, live]
    G = (np.sqrt(lam)[:, None] * vec.T) @ (W_DxM * col)  # [K, M], whitened and weighted
    U, S, _ = np.linalg.svd(G, full_matrices=False)
    P = (vec / np.sqrt(lam)) @ U  # z = Uᵀ Λ^-½ Vᵀ p: whitened coordinates of the data, ordered by S
    V = U.T @ (np.sqrt(lam)[:, None] * (vec.T @ W_DxM))  # exact on the data's span: Vᵀ Pᵀ p = Wᵀ p
    return Factors(P_DxK=P, V_KxM=V, B_M=Bk.reshape(-1), w_HxN=wk, c_DxH=c_DxH, b_H=b_H, singular_values=S)


def truncate(f: Factors, base, rank: int, matmul_dtype: str = "float32") -> dict:
    """The compressed params of rank ``rank`` (at most the data's rank) from :func:`factorise`."""
    if rank < 1:
        raise HelijaxError(f"relu-net compression rank must be at least 1 (got {rank})")
    r = min(rank, f.P_DxK.shape[1])
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return {"base": dataclasses.replace(base, coef=f32(base.coef)), "P": f32(f.P_DxK[:, :r]),
            "V": jnp.asarray(f.V_KxM[:r], jnp.dtype(matmul_dtype)), "B": f32(f.B_M), "w": f32(f.w_HxN),
            "c": f32(f.c_DxH), "b": f32(f.b_H)}


def compress(params, activity_HxN, sigma_DxD, rank: int, scale_H=None, fold_always_on: bool = True) -> dict:
    """relu-net ``params`` compressed to rank ``rank`` (module docstring): a plain pytree for :func:`predict_window`."""
    f = factorise(params["heads"], activity_HxN, sigma_DxD, scale_H, fold_always_on)
    return truncate(f, params["base"], rank)


# ----------------------------------------------------------------------------- choosing the rank on validation


@dataclasses.dataclass(frozen=True)
class Choice:
    """What :func:`choose` picked and why (JSON-ready through :meth:`as_json`)."""

    rank: int
    units_kept: int  # of H · N
    units_dead: int  # never active on the training windows, or w = 0
    units_folded: int  # active on every training window, folded into the linear term
    val_rms: dict  # "uncompressed": [6], rank (str): [6]
    tolerance: float
    met: bool  # whether some rank of the grid met the tolerance (else the largest is kept)

    def as_json(self) -> dict:
        return dataclasses.asdict(self)


def choose(params, prepared, config: ReluCompressConfig | None = None) -> tuple[dict, Choice]:
    """Compress a fitted relu-net: statistics on the training split, the rank chosen on the validation split.

    The smallest rank of ``config.ranks`` whose validation one-step RMS is, on
    every component, at most ``(1 + config.one_step_tolerance)`` × the
    uncompressed model's. The test split is never read.
    """
    config = ReluCompressConfig() if config is None else config
    train, val = prepared.splits["train"], prepared.splits["val"]
    heads = params["heads"]
    activity = np.asarray(relu.unit_activity_on_split(heads, train))
    scale = one_step_rms(relu.predict_window, params, train) if config.weight_by_error else None
    f = factorise(heads, activity, second_moment(train), scale, config.fold_always_on, config.eigen_floor)
    w = np.asarray(heads["w"])
    folded = int(np.sum((activity >= 1.0) & (w != 0))) if config.fold_always_on else 0
    dead = int(np.sum((activity <= 0.0) | (w == 0)))
    ref = one_step_rms(relu.predict_window, params, val)
    val_rms = {"uncompressed": ref.tolist()}
    chosen, met = None, False
    for r in sorted(config.ranks):
        cparams = truncate(f, params["base"], r)
        got = one_step_rms(predict_window, cparams, val)
        val_rms[str(r)] = got.tolist()
        chosen = cparams
        if np.all(got <= ref * (1.0 + config.one_step_tolerance)):
            met = True
            break
    return chosen, Choice(rank=rank(chosen), units_kept=w.size - dead - folded, units_dead=dead,
                          units_folded=folded, val_rms=val_rms, tolerance=config.one_step_tolerance, met=met)
