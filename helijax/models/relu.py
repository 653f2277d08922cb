"""The ReLU Network Model (Section IV, Eq. 6–8): Quadratic Lag plus six one-hidden-layer heads.

    f = P β(x_t) + Σ_i Q_i β(y_{t−i}) + η(p_t)                      (Eq. 6)
    η(p_t) = wᵀ φ(Wᵀ p_t + B) + b,   φ(z) = max(0, z)                (Eq. 7, 8)

P, Q are the Quadratic Lag fit (closed form, then frozen); one network η per
component of f (the paper's six independent sub-problems, Section IV-B). The six
heads are one pytree stacked along a leading head axis, so one ``vmap``/einsum
evaluates and trains all of them.

Params of a fitted model (what ``ModelSpec.fit`` returns and ``save`` writes)::

    {"base": <Quadratic Lag params>,            frozen P, Q (helijax.models.linear)
     "heads": {"W": [6, D, N], "B": [6, N],     hidden layer, acting on raw p_t
               "w": [6, N],    "b": [6]}}       output layer

The heads always act on the *raw* window p_t (mixed units: m/s, rad/s, sticks,
stick rates). A recipe that trains on standardised inputs folds the
standardisation into W, B when it finishes (:func:`fold_standardisation`).

Axis legend: H heads (6), E examples, B minibatch, K lags, D window width
(K + 1) · 15, N hidden units.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from helijax.errors import HelijaxError

NUM_HEADS = 6  # components of f: f_v (3, m/s²) and f_ω (3, rad/s²)


# ----------------------------------------------------------------------------- the network η


def hidden(heads, x_HxExD):
    """Hidden activations φ(Wᵀ p + B) of every head (Eq. 7–8): ``[H, E, D] -> [H, E, N]``."""
    z_HxExN = jnp.einsum("hed,hdn->hen", x_HxExD, heads["W"]) + heads["B"][:, None, :]
    return jnp.maximum(z_HxExN, 0.0)


def eta(heads, x_HxExD):
    """η of Eq. 7 for each head on its own inputs: ``[H, E, D] -> [H, E]``."""
    h_HxExN = hidden(heads, x_HxExD)
    return jnp.einsum("hen,hn->he", h_HxExN, heads["w"]) + heads["b"][:, None]


def eta_shared(heads, p_ExD, W_mm=None):
    """η of all heads on one set of windows ``[E, D] -> [E, H]`` (prediction).

    ``W_mm``: W in a matmul dtype (bf16 for a bf16-trained run's validation; the
    windows are cast to it, accumulation stays fp32). Head-major ``[H, E, N]``
    activations: 1.8x faster on the CPU than ``[E, H, N]`` (the reduction over N
    then runs along contiguous memory).
    """
    W = heads["W"] if W_mm is None else W_mm
    p_HxExD = jnp.broadcast_to(p_ExD.astype(W.dtype)[None], (W.shape[0],) + p_ExD.shape)
    z_HxExN = jnp.einsum("hed,hdn->hen", p_HxExD, W, preferred_element_type=jnp.float32) + heads["B"][:, None]
    return jnp.einsum("hen,hn->eh", jnp.maximum(z_HxExN, 0.0), heads["w"]) + heads["b"][None]


def hidden_activations(params, win_ExKx15):
    """φ(Wᵀ p_t + B) of a fitted model on windows: ``[E, K+1, 15] -> [H, E, N]`` (paper Fig. 7)."""
    p_ExD = win_ExKx15.reshape(win_ExKx15.shape[0], -1)
    z_HxExN = jnp.einsum("ed,hdn->hen", p_ExD, params["heads"]["W"]) + params["heads"]["B"][:, None, :]
    return jnp.maximum(z_HxExN, 0.0)


def unit_activity(params, p_ExD, chunk: int = 8192):
    """Fraction of the windows ``p_ExD`` on which each hidden unit is active: ``-> [H, N]`` (Fig. 4).

    ``params`` is a fitted model or just its heads; ``p_ExD`` flat windows in the
    units the heads act on (raw p_t for a fitted model).

    A unit that is active on 0 % or 100 % of the training set is useless (Section
    V-C): always off, it gets no gradient; always on, it is linear in p.
    """
    heads = params.get("heads", params)
    p_ExD = jnp.asarray(p_ExD)
    count = jnp.zeros(heads["B"].shape, jnp.float32)
    for s in range(0, p_ExD.shape[0], chunk):
        count = count + _active_count(heads, p_ExD[s : s + chunk])
    return count / p_ExD.shape[0]


@jax.jit
def _active_count(heads, p_ExD):
    z_EHN = jnp.einsum("ed,hdn->ehn", p_ExD, heads["W"]) + heads["B"][None]
    return jnp.sum(z_EHN > 0, axis=0).astype(jnp.float32)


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
    B_HxN = -frac_HxN * norm2_HxN
    if unit_gain:
        gain_HxN = 1.0 / jnp.maximum(norm2_HxN, 1e-12)
        W_HxNxD, B_HxN = W_HxNxD * gain_HxN[..., None], B_HxN * gain_HxN
    return _heads(jnp.swapaxes(W_HxNxD, 1, 2), B_HxN)


def init_gaussian(key, width: int, num_units: int, scale: float, num_heads: int = NUM_HEADS):
    """Conventional init (the paper's ablation): W ~ N(0, scale²), B = 0, output layer 0."""
    W_HxDxN = scale * jax.random.normal(key, (num_heads, width, num_units))
    return _heads(W_HxDxN, jnp.zeros((num_heads, num_units)))


def _heads(W_HxDxN, B_HxN):
    num_heads, _, num_units = W_HxDxN.shape
    return {
        "W": W_HxDxN.astype(jnp.float32),
        "B": B_HxN.astype(jnp.float32),
        "w": jnp.zeros((num_heads, num_units), jnp.float32),
        "b": jnp.zeros((num_heads,), jnp.float32),
    }


def fold_standardisation(heads, mean_D, inv_std_D, target_std_H=None):
    """Heads trained on (p − m) · s with targets divided by σ  ->  the same function of raw p, in f units.

    W' = s W, B' = B − m·W' (inputs); w' = σ w, b' = σ b (outputs).
    """
    W = heads["W"] * inv_std_D[None, :, None]
    B = heads["B"] - jnp.einsum("d,hdn->hn", mean_D, W)
    sigma_H = jnp.ones_like(heads["b"]) if target_std_H is None else jnp.asarray(target_std_H, jnp.float32)
    return dict(heads, W=W, B=B, w=heads["w"] * sigma_H[:, None], b=heads["b"] * sigma_H)


# ----------------------------------------------------------------------------- the whole model (Eq. 6)


def predict_window(params, win_ExKx15):
    """f of Eq. 6 on windows ``[E, K+1, 15]`` (oldest first): Quadratic Lag + η, ``-> [E, 6]``."""
    p_ExD = win_ExKx15.reshape(win_ExKx15.shape[0], -1)
    return base_predict_window(params["base"], win_ExKx15) + eta_shared(params["heads"], p_ExD)


def predict(params, split):
    """Eq. 6 on every example of ``split`` (chunked): ``-> [E, 6]``."""
    from helijax.models import predict_split

    return predict_split(predict_window, params, split)


# ----------------------------------------------------------------------------- the frozen base (P, Q)


def base_fit(prepared):
    """Closed-form Quadratic Lag fit (Eq. 5) on the training split: the frozen P, Q of Eq. 6 (float32)."""
    from helijax.models import linear

    base = linear.fit(prepared, model="quadratic-lag")
    return dataclasses.replace(base, coef=jnp.asarray(base.coef, jnp.float32))


def base_predict_window(base, win_ExKx15):
    """Quadratic Lag prediction on windows ``[E, K+1, 15] -> [E, 6]``."""
    from helijax.models import linear

    return linear.predict_window(base, win_ExKx15)


# ----------------------------------------------------------------------------- save / load

_META = "relu.json"


def save(params, directory):
    """Write a fitted model to ``directory``: the base via :mod:`linear`, the heads as orbax arrays."""
    import orbax.checkpoint as ocp

    from helijax.models import linear

    directory = os.path.abspath(os.fspath(directory))
    os.makedirs(directory, exist_ok=True)
    linear.save(dataclasses.replace(params["base"], coef=np.asarray(params["base"].coef, np.float64)),
                os.path.join(directory, "base"))
    W = params["heads"]["W"]
    meta = {"model": "relu-net", "num_heads": int(W.shape[0]), "width": int(W.shape[1]),
            "hidden_units": int(W.shape[2])}
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(os.path.join(directory, "heads"), jax.device_get(params["heads"]), force=True)
    ckptr.wait_until_finished()
    with open(os.path.join(directory, _META), "w") as fh:
        json.dump(meta, fh, indent=1)


def load(directory):
    """Read a model written by :func:`save`."""
    import orbax.checkpoint as ocp

    from helijax.models import linear

    directory = os.path.abspath(os.fspath(directory))
    if not os.path.exists(os.path.join(directory, _META)):
        raise HelijaxError(f"{directory}: not a saved relu-net model (no {_META})")
    with open(os.path.join(directory, _META)) as fh:
        meta = json.load(fh)
    shapes = {"W": (meta["num_heads"], meta["width"], meta["hidden_units"]),
              "B": (meta["num_heads"], meta["hidden_units"]), "w": (meta["num_heads"], meta["hidden_units"]),
              "b": (meta["num_heads"],)}
    abstract = {k: jax.ShapeDtypeStruct(v, jnp.float32) for k, v in shapes.items()}
    heads = ocp.StandardCheckpointer().restore(os.path.join(directory, "heads"), abstract)
    base = linear.load(os.path.join(directory, "base"))
    return {"base": dataclasses.replace(base, coef=jnp.asarray(base.coef, jnp.float32)),
            "heads": jax.tree.map(jnp.asarray, heads)}


def num_params(heads) -> int:
    """Trainable parameters of the heads."""
    return int(sum(np.prod(a.shape) for a in jax.tree.leaves(heads)))


# ----------------------------------------------------------------------------- registry entry


def fit(prepared, config=None, key=None):
    """Fit relu-net on ``prepared`` (Quadratic Lag, then the six heads; see :func:`helijax.training.fit`)."""
    from helijax import training

    config = config or training.FitConfig()
    key = jax.random.PRNGKey(0) if key is None else key
    params, _ = training.fit(prepared, config.recipe, key, ckpt_dir=config.checkpoint_dir, resume=config.resume,
                             progress=config.progress)
    return params


def unit_activity_on_split(params, split, chunk: int = 8192):
    """:func:`unit_activity` over every example of ``split`` without materialising its windows: ``[H, N]``."""
    from helijax import features

    heads = params.get("heads", params)
    count = jnp.zeros(heads["B"].shape, jnp.float32)
    index = np.asarray(split.index)
    for s in range(0, index.shape[0], chunk):
        count = count + _active_count(heads, features.flat_window(split.xy, index[s : s + chunk], split.num_lags))
    return count / index.shape[0]


def _add_arguments(group) -> None:
    # The flag names, with relu- aliases (all models share one parser).
    group.add_argument("--recipe", "--relu-recipe", dest="relu_recipe", choices=("paper", "fast", "tiny"),
                       default=None, help="relu-net: training recipe (default fast; paper = Section V-B)")
    group.add_argument("--hidden-units", "--relu-hidden-units", dest="relu_hidden_units", type=int, default=None,
                       help="relu-net: hidden units N per head (paper 2500)")
    group.add_argument("--init", "--relu-init", dest="relu_init", choices=("exemplar", "gaussian"), default=None,
                       help="relu-net: initialisation (Section V-C; default exemplar)")
    group.add_argument("--steps", "--relu-steps", dest="relu_steps", type=int, default=None,
                       help="relu-net: SGD steps (paper 200000, fast 20000); paper halves the rate at half of them")
    group.add_argument("--learning-rate", "--relu-learning-rate", dest="relu_learning_rate", type=float,
                       default=None, help="relu-net: peak learning rate for the mean-squared loss")
    group.add_argument("--matmul-dtype", "--relu-matmul-dtype", dest="relu_matmul_dtype",
                       choices=("float32", "bfloat16"), default=None,
                       help="relu-net: operand type of the step's two big matmuls (paper/fast: bfloat16)")
    group.add_argument("--checkpoint-every", "--relu-checkpoint-every", dest="relu_checkpoint_every", type=int,
                       default=None, help="relu-net: steps between orbax checkpoints in OUT/checkpoints")
    group.add_argument("--resume", "--relu-resume", dest="relu_resume", action="store_true",
                       help="relu-net: continue the run checkpointed in OUT/checkpoints")


def _config_from_args(args):
    from helijax import training

    names = ("hidden_units", "init", "steps", "learning_rate", "matmul_dtype")
    overrides = {k: getattr(args, f"relu_{k}") for k in names if getattr(args, f"relu_{k}", None) is not None}
    recipe = training.Recipe.named(getattr(args, "relu_recipe", None) or "fast")
    if "steps" in overrides:
        # Keep the schedule's shape: halve at half the run, and check at least at the end.
        overrides["decay_step"] = max(1, overrides["steps"] // 2)
        overrides["warmup_steps"] = min(recipe.warmup_steps, overrides["steps"] // 10)
    every = getattr(args, "relu_checkpoint_every", None)
    if every is not None:
        chunk = min(recipe.chunk, every)
        overrides.update(checkpoint_every=every, chunk=chunk, eval_every=max(chunk, recipe.eval_every // chunk * chunk))
    recipe = training.Recipe.named(recipe.name, **overrides).validate()
    out = getattr(args, "out", None)
    return training.FitConfig(recipe=recipe, checkpoint_dir=os.path.join(out, "checkpoints") if out else None,
                              resume=bool(getattr(args, "relu_resume", False)))


def _spec():
    from helijax.models import ModelSpec

    return ModelSpec(
        name="relu-net",
        description="ReLU Network Model, Eq. 6-8: Quadratic Lag (frozen) + six one-hidden-layer ReLU heads",
        fit=fit,
        predict_window=predict_window,
        predict=predict,
        save=save,
        load=load,
        add_arguments=_add_arguments,
        config_from_args=_config_from_args,
    )


RELU_NET = _spec()
