"""The ReLU Network Model (Section IV, Eq. 6–8): Quadratic Lag plus six one-hidden-layer heads.

    f = P β(x_t) + Σ_i Q_i β(y_{t−i}) + η(p_t)                      (Eq. 6)
    η(p_t) = wᵀ φ(Wᵀ p_t + B) + b,   φ(z) = max(0, z)                (Eq. 7, 8)

P, Q are the Quadratic Lag fit (closed form, then frozen); one network η per
component of f (the paper's six independent sub-problems, Section IV-B). The six
heads are one pytree stacked along a leading head axis, so one batched matmul
evaluates and trains all of them.

This module is the one home of Eq. 7: :func:`preactivation` is the per-head form
(each head on its own inputs, as in training) and :func:`preactivation_shared`
the shared-input form (every head on the same windows, as in prediction).
Training, validation, prediction, unit activity, Fig. 7 and relu-deep's layers
all go through them.

Params of a fitted model::

    {"base": <Quadratic Lag LinearParams>,     frozen P, Q (helijax.models.linear)
     "heads": {"W": [H, D, N], "B": [H, N],    hidden layer, acting on raw p_t
               "w": [H, N],    "b": [H]}}      output layer

The heads always act on the *raw* window p_t (mixed units: m/s, rad/s, sticks,
stick rates). A recipe that trains on standardised inputs folds the
standardisation into W, B when it finishes (:func:`fold_standardisation`).

Axis legend: H heads (6), E examples, D flat window width (K + 1) · F, N hidden units.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from helijax import features
from helijax.configs import BASE_CANDIDATES, ReluRecipe
from helijax.errors import HelijaxError
from helijax.models import base_choice, check_window_width, linear, require_arrays, residual_spec

NUM_HEADS = 6  # components of f: f_v (3, m/s²) and f_ω (3, rad/s²)
HEAD_KEYS = ("W", "B", "w", "b")

# ----------------------------------------------------------------------------- Eq. 7


def phi(z):
    """The ReLU of Eq. 8, φ(z) = max(0, z)."""
    return jax.nn.relu(z)


def preactivation(W_HxDxN, bias_HxN, x_HxExD):
    """``Wᵀ p + B`` of every head on its own inputs (Eq. 7): ``[H, E, D] -> [H, E, N]``, fp32 accumulation.

    ``x`` and ``W`` share a dtype (bf16 operands for a bf16 run); the bias and the
    result are fp32.
    """
    z_HxExN = jnp.einsum("hed,hdn->hen", x_HxExD, W_HxDxN, preferred_element_type=jnp.float32)
    return z_HxExN + bias_HxN[:, None, :]


def preactivation_shared(W_HxDxN, bias_HxN, p_ExD):
    """``Wᵀ p + B`` of every head on the same windows: ``[E, D] -> [H, E, N]`` (head-major: the reduction
    over N in :func:`eta_shared` then runs along contiguous memory)."""
    p_HxExD = jnp.broadcast_to(p_ExD.astype(W_HxDxN.dtype)[None], (W_HxDxN.shape[0],) + p_ExD.shape)
    return preactivation(W_HxDxN, bias_HxN, p_HxExD)


def output(heads, a_HxExN):
    """The output layer ``wᵀ a + b`` of each head: ``[H, E, N] -> [H, E]``."""
    return jnp.einsum("hen,hn->he", a_HxExN, heads["w"]) + heads["b"][:, None]


def eta(heads, x_HxExD):
    """η of Eq. 7 for each head on its own inputs: ``[H, E, D] -> [H, E]``."""
    return output(heads, phi(preactivation(heads["W"], heads["B"], x_HxExD)))


def eta_shared(heads, p_ExD, W_mm=None):
    """η of all heads on one set of windows ``[E, D] -> [E, H]`` (prediction).

    ``W_mm``: W in a matmul dtype (bf16 for a bf16-trained run's validation; the
    windows are cast to it, accumulation stays fp32).
    """
    W = heads["W"] if W_mm is None else W_mm
    a_HxExN = phi(preactivation_shared(W, heads["B"], p_ExD))
    return jnp.einsum("hen,hn->eh", a_HxExN, heads["w"]) + heads["b"][None]


def hidden_activations(params, win_ExWxF):
    """φ(Wᵀ p_t + B) of a fitted model on windows: ``[E, W, F] -> [H, E, N]`` (paper Fig. 7)."""
    heads = params["heads"]
    return phi(preactivation_shared(heads["W"], heads["B"], win_ExWxF.reshape(win_ExWxF.shape[0], -1)))


@jax.jit
def active_count(heads, p_ExD):
    """How many of the windows ``p_ExD`` each unit is active on: ``-> [H, N]`` (float32 counts)."""
    z_HxExN = preactivation_shared(heads["W"], heads["B"], p_ExD)
    return jnp.sum(z_HxExN > 0, axis=1).astype(jnp.float32)


def unit_activity_on_split(params, split, chunk: int = 8192):
    """Fraction of ``split``'s windows on which each hidden unit is active: ``-> [H, N]`` (Fig. 4).

    ``params`` is a fitted model or just its heads, acting on raw p_t. A unit
    active on 0 % or 100 % of the training set is useless (Section V-C): always
    off, it gets no gradient; always on, it is linear in p.
    """
    heads = params.get("heads", params)
    count = jnp.zeros(heads["B"].shape, jnp.float32)
    index = np.asarray(split.index)
    for s in range(0, index.shape[0], chunk):
        count = count + active_count(heads, features.flat_window(split.xy, index[s : s + chunk], split.num_lags))
    return count / index.shape[0]


def output_curvature(heads, p_ExD, iterations: int = 50):
    """λ_max of each head's output-layer Hessian of the mean squared error, (2/E) AᵀA, at these windows: ``[H]``.

    A = φ(Wᵀp + B) are the hidden activations. Heavy-ball SGD with momentum μ on
    this quadratic is stable only for a rate below 2(1 + μ)/λ_max: the rate an
    initialisation allows (power iteration, from a fixed start).
    """
    a_HxExN = phi(preactivation_shared(heads["W"], heads["B"], jnp.asarray(p_ExD)))
    v_HxN = jnp.ones(a_HxExN.shape[::2], jnp.float32)
    for _ in range(iterations):
        v_HxN = jnp.einsum("hen,he->hn", a_HxExN, jnp.einsum("hen,hn->he", a_HxExN, v_HxN))
        v_HxN = v_HxN / jnp.maximum(jnp.linalg.norm(v_HxN, axis=-1, keepdims=True), 1e-30)
    Av_HxE = jnp.einsum("hen,hn->he", a_HxExN, v_HxN)
    return 2.0 * jnp.sum(Av_HxE**2, axis=-1) / a_HxExN.shape[1]


# ----------------------------------------------------------------------------- initialisation


def init_exemplar(key, windows_ExD, num_units: int, num_heads: int = NUM_HEADS, unit_gain: bool = False):
    """Exemplar initialisation (Section V-C): W_i is a random training window, B_i puts the threshold on [0, W_i].

    Unit i is active where W_iᵀp + B_i > 0 with B_i = −u_i |W_i|², u_i ~ U(0, 1):
    the exemplar itself (p = W_i) is on the active side and the origin on the
    inactive side, so no unit starts always on or always off. Each head draws its
    own exemplars. ``unit_gain`` divides W_i and B_i by |W_i|² (the same hyperplane,
    so the same active set; the pre-activation is 1 − u_i at the exemplar), which
    keeps activations O(1) for Adam. The output layer starts at zero, so the
    untrained model *is* the Quadratic Lag Model (η = 0).
    """
    windows_ExD = jnp.asarray(windows_ExD)
    num_examples, _ = windows_ExD.shape
    if num_examples < 1 or num_units < 1:
        raise HelijaxError(f"exemplar init needs at least one window and one unit (got {num_examples}, {num_units})")
    key_pick, key_frac = jax.random.split(key)
    pick_HxN = jax.random.randint(key_pick, (num_heads, num_units), 0, num_examples)
    W_HxNxD = windows_ExD[pick_HxN]
    frac_HxN = jax.random.uniform(key_frac, (num_heads, num_units))
    norm2_HxN = jnp.sum(W_HxNxD**2, axis=-1)
    bias_HxN = -frac_HxN * norm2_HxN
    if unit_gain:
        gain_HxN = 1.0 / jnp.maximum(norm2_HxN, 1e-12)
        W_HxNxD, bias_HxN = W_HxNxD * gain_HxN[..., None], bias_HxN * gain_HxN
    return _heads(jnp.swapaxes(W_HxNxD, 1, 2), bias_HxN)


def init_gaussian(key, width: int, num_units: int, scale: float, num_heads: int = NUM_HEADS):
    """Conventional init (the paper's ablation): W ~ N(0, scale²), B = 0, output layer 0."""
    W_HxDxN = scale * jax.random.normal(key, (num_heads, width, num_units))
    return _heads(W_HxDxN, jnp.zeros((num_heads, num_units)))


def _heads(W_HxDxN, bias_HxN):
    num_heads, _, num_units = W_HxDxN.shape
    return {
        "W": W_HxDxN.astype(jnp.float32),
        "B": bias_HxN.astype(jnp.float32),
        "w": jnp.zeros((num_heads, num_units), jnp.float32),
        "b": jnp.zeros((num_heads,), jnp.float32),
    }


def fold_standardisation(heads, mean_D, inv_std_D, target_std_H=None):
    """Heads trained on (p − m) · s with targets divided by σ  ->  the same function of raw p, in f units.

    W' = s W, B' = B − m·W' (inputs); w' = σ w, b' = σ b (outputs).
    """
    W = heads["W"] * inv_std_D[None, :, None]
    bias = heads["B"] - jnp.einsum("d,hdn->hn", mean_D, W)
    sigma_H = jnp.ones_like(heads["b"]) if target_std_H is None else jnp.asarray(target_std_H, jnp.float32)
    return dict(heads, W=W, B=bias, w=heads["w"] * sigma_H[:, None], b=heads["b"] * sigma_H)


# ----------------------------------------------------------------------------- the whole model (Eq. 6)


def predict_window(params, win_ExWxF):
    """f of Eq. 6 on windows ``[E, W, F]`` (oldest first): Quadratic Lag + η, ``-> [E, 6]``."""
    p_ExD = win_ExWxF.reshape(win_ExWxF.shape[0], -1)
    return linear.predict_window(params["base"], win_ExWxF) + eta_shared(params["heads"], p_ExD)


def base_fit(prepared, config=None, base: str = "quadratic-lag", choice=None):
    """The frozen base of Eq. 6, fitted in closed form on the training split (float32).

    ``"quadratic-lag"``: the paper's P, Q (Eq. 5). ``"auto"``: per component, the
    closed-form model, plain or fitted under state noise, with the best validation score
    one step ahead and in free runs (:func:`helijax.models.base_choice.fit_free_run`,
    ``choice`` its settings). ``"auto-one-step"``: per component, the lowest one-step
    validation RMS (:func:`helijax.models.linear.fit_mixed`; the ablation).
    """
    if base == "auto":
        fitted = base_choice.fit_free_run(prepared, config, choice)
    else:
        fitted = linear.fit_mixed(prepared, BASE_CANDIDATES if base == "auto-one-step" else (base,), config)
    return dataclasses.replace(fitted, coef=jnp.asarray(fitted.coef, jnp.float32))


# ----------------------------------------------------------------------------- parameters as arrays


def to_arrays(params) -> tuple[dict, dict]:
    base_arrays, base_desc = linear.to_arrays(params["base"])
    arrays = {f"base_{k}": v for k, v in base_arrays.items()}
    arrays.update({f"heads_{k}": np.asarray(params["heads"][k]) for k in HEAD_KEYS})
    W = params["heads"]["W"]
    return arrays, {"base": base_desc, "num_heads": int(W.shape[0]), "width": int(W.shape[1]),
                    "hidden_units": int(W.shape[2])}


def from_arrays(arrays: dict, description: dict):
    require_arrays(arrays, [f"heads_{k}" for k in HEAD_KEYS], "relu-net")
    base = linear.from_arrays(arrays, description.get("base", {}), prefix="base_")
    heads = {k: jnp.asarray(arrays[f"heads_{k}"]) for k in HEAD_KEYS}
    H, D, N = heads["W"].shape if heads["W"].ndim == 3 else (0, 0, 0)
    want = {"W": (H, D, N), "B": (H, N), "w": (H, N), "b": (H,)}
    bad = [k for k in HEAD_KEYS if heads[k].shape != want[k]]
    if H != NUM_HEADS or bad:
        raise HelijaxError(f"relu-net heads have inconsistent shapes {({k: heads[k].shape for k in HEAD_KEYS})}")
    check_window_width(base, D, "relu-net")
    return {"base": dataclasses.replace(base, coef=jnp.asarray(base.coef, jnp.float32)), "heads": heads}


RELU_NET = residual_spec("relu-net", "ReLU Network Model, Eq. 6-8: Quadratic Lag (frozen) + six one-hidden-layer "
                         "ReLU heads", predict_window, to_arrays, from_arrays, ReluRecipe,
                         title="ReLU Network (Eq. 6-8)", label="ReLU Net", colour="#D55E00", marker="v")
