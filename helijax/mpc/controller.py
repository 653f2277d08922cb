"""The receding-horizon controller: gradient-based shooting through a model's rollout, warm-started.

At each control step t the controller holds a plan ``u_TxC`` (sticks for
t … t + T − 1). It rolls the plan out through its model (a learned
:class:`~helijax.fitted.Model` via :class:`LearnedDynamics`, or the simulator
itself), scores the predicted states against the task's reference with the
stage cost below, takes ``iterations`` Adam steps on the plan with the gradient
``∂J/∂u`` from ``jax.grad`` (projected back onto the stick box [−1, 1], or onto
the box and stick rates of the model's data: :class:`StickBounds`), applies
the plan's first control, and shifts the plan (and Adam's moments) by one step
as the next solve's warm start. Replanning slower than the model rate (every
``replan`` control steps) flies the plan's first ``replan`` controls and shifts by
as many.

Stage cost (every term is (error / scale)², so an error of one scale costs 1;
scales in :class:`~helijax.configs.MpcCost`), averaged over the horizon::

    J = 1/T Σ_{k=1..T} w_k [ |r_k − r*_k|²/σ_r² + |Cv_k − v*_k|²/σ_v² + θ_k²/σ_θ² + |ω_k − ω*_k|²/σ_ω² ]
      + 1/T Σ_{k=0..T−1} [ |u_k − u_trim|²/σ_u² + |(u_k − u_{k−1})/Δt|²/σ_u̇² ]

with w_k = 1 and w_T = ``terminal_weight``; θ_k the angle between the predicted
and reference attitudes, through the smooth, sign-free 4(1 − (q·q*)²) =
4 sin²(θ/2) ≈ θ²; u_{−1} the control applied last.

Why gradient shooting and not MPPI: the expensive model (relu-net, six heads of
2500 units on a 390-wide window) costs ≈ 12 MFLOP per predicted sample, so
one 50-step rollout is ≈ 0.6 GFLOP. MPPI needs hundreds of sampled rollouts
per step for four sticks over 50 steps; a gradient step costs about three
rollouts' worth (forward and reverse) and the warm start carries the plan, so a
few steps per control interval track a moving optimum. The models are pure and
differentiable by design (:mod:`helijax.fitted`), and Adam's per-coordinate
scaling handles the horizon's spread of gradient sizes (early sticks move every
later state, late ones few).

Axis legend: T horizon steps, C controls, W window rows, F features per row.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from helijax import dynamics, features, rotations
from helijax.configs import MpcCost, MpcSolver
from helijax.fitted import Model
from helijax.models import linear, relu_compress
from helijax.mpc.tasks import Track

# ----------------------------------------------------------------------------- the controller's models


@struct.dataclass
class LearnedDynamics:
    """A fitted :class:`~helijax.fitted.Model` as the controller's model; its context is the window of the past.

    The context is the window ``[W, F]`` of the last W samples *before* now
    (observed v, ω and the sticks the controller applied): exactly what a real
    controller has. Rolling out from now, the window's newest row becomes
    ``[x(s_t), u_0, u̇_0]`` with the plan's first control, and each later
    control enters the step after it (:meth:`Model.step` reads the control of
    a sample from the window's newest row).
    """

    model: Model

    def init_context(self, s, u_trim_C, plant0):
        """History before the start: the vehicle at ``s`` with the trim sticks held (u̇ = 0); no plant access."""
        del plant0
        _, _, v, w = dynamics.split_state(s)
        rows = self.model.window_len
        return self.model.window(jnp.tile(v, (rows, 1)), jnp.tile(w, (rows, 1)), jnp.tile(u_trim_C, (rows, 1)))

    def observe(self, ctx_WxF, s, u_C, plant_next):
        """After applying ``u_C`` at state ``s``: the window gains the row of this sample."""
        del plant_next
        return features.shift_window(ctx_WxF, s, self.model.control_row(ctx_WxF, u_C))

    def rollout(self, ctx_WxF, s, u_TxC):
        """Predicted states ``[T, 13]`` after each control of ``u_TxC`` (the first acts from now)."""
        win = self.observe(ctx_WxF, s, u_TxC[0], None)
        # Model.rollout's k-th control enters the window after step k; the last one reaches no state.
        return self.model.rollout(s, win, jnp.concatenate([u_TxC[1:], u_TxC[-1:]]))


def controller_model(model: Model, matmul_dtype: str = "float32") -> Model:
    """The controller's copy of ``model``: a relu-net runs its η (Eq. 7) through :func:`relu_eta` in ``matmul_dtype``.

    A predicted sample of relu-net streams its six heads' first-layer W
    (6 × 390 × 2500, 23 MB in fp32) once forward and once in the reverse pass;
    that is the controller's dominant cost. The real-time answer is a compressed
    relu-net (:func:`helijax.fitted.compress`: dead units dropped, a low-rank
    first layer chosen on validation), which is returned as it is: its layers
    are small enough that plain fp32 autodiff is the fast path. For the
    uncompressed heads, in bf16 (fp32 accumulation, the operands its ``fast``
    and ``paper`` training steps used) with W also stored transposed for the
    reverse pass, a gradient costs about 40 % of the fp32 autodiff one when many
    flights are flown together. Other models, and ``"float32"``, are returned as they are.
    """
    params = model.params
    if relu_compress.is_compressed(params):
        return model
    if matmul_dtype == "float32" or not (isinstance(params, dict) and "heads" in params):
        return model
    return dataclasses.replace(model, params={"base": params["base"], "eta": relu_eta_params(params["heads"],
                                                                                           matmul_dtype)},
                               predict_window=relu_predict_window)


def relu_eta_params(heads, matmul_dtype: str) -> dict:
    """relu-net's heads laid out for :func:`relu_eta`: W ``[D, H·N]`` and Wᵀ ``[H·N, D]`` in ``matmul_dtype``."""
    W_HxDxN = jnp.asarray(heads["W"])
    H, D, N = W_HxDxN.shape
    dtype = jnp.dtype(matmul_dtype)
    return {"W_DxM": jnp.transpose(W_HxDxN, (1, 0, 2)).reshape(D, H * N).astype(dtype),
            "Wt_MxD": jnp.transpose(W_HxDxN, (0, 2, 1)).reshape(H * N, D).astype(dtype),
            "B_M": jnp.asarray(heads["B"], jnp.float32).reshape(H * N),
            "w_HxN": jnp.asarray(heads["w"], jnp.float32), "b_H": jnp.asarray(heads["b"], jnp.float32)}


def _relu_eta_forward(eta, p_ExD):
    """η of every head and the active-unit mask: ``[E, D] -> ([E, H], [E, H, N])``."""
    a_ExM = jnp.dot(p_ExD.astype(eta["W_DxM"].dtype), eta["W_DxM"], preferred_element_type=jnp.float32) + eta["B_M"]
    a_ExHxN = a_ExM.reshape(p_ExD.shape[0], *eta["w_HxN"].shape)
    return jnp.einsum("ehn,hn->eh", jax.nn.relu(a_ExHxN), eta["w_HxN"]) + eta["b_H"], a_ExHxN > 0


@jax.custom_vjp
def relu_eta(eta, p_ExD):
    """relu-net's η (Eq. 7) of all six heads on flat windows ``[E, D] -> [E, 6]``; differentiable in ``p`` only.

    The reverse pass is ∂η_h/∂p = W_h (w_h ⊙ 1[a_h > 0]) as one plain matmul with
    the stored Wᵀ (no transposed operand for XLA to fold). The weights are
    constants of the controller: their cotangent is zero by design.
    """
    return _relu_eta_forward(eta, p_ExD)[0]


def _relu_eta_fwd(eta, p_ExD):
    out, mask = _relu_eta_forward(eta, p_ExD)
    return out, (eta, mask)


def _relu_eta_bwd(res, ct_ExH):
    eta, mask_ExHxN = res
    g_ExM = jnp.where(mask_ExHxN, ct_ExH[:, :, None] * eta["w_HxN"][None], 0.0).reshape(ct_ExH.shape[0], -1)
    ct_p = jnp.dot(g_ExM.astype(eta["Wt_MxD"].dtype), eta["Wt_MxD"], preferred_element_type=jnp.float32)
    return jax.tree.map(jnp.zeros_like, eta), ct_p


relu_eta.defvjp(_relu_eta_fwd, _relu_eta_bwd)


def relu_predict_window(params, win_ExWxF):
    """relu-net's f (Eq. 6) on windows ``[E, W, F]`` with :func:`relu_eta`: Quadratic Lag + η, ``-> [E, 6]``."""
    p_ExD = win_ExWxF.reshape(win_ExWxF.shape[0], -1)
    return linear.predict_window(params["base"], win_ExWxF) + relu_eta(jax.lax.stop_gradient(params["eta"]), p_ExD)


# ----------------------------------------------------------------------------- cost


def attitude_error_sq(q_Tx4, q_ref_Tx4):
    """4 sin²(θ/2) = 4 (1 − (q·q*)²) ≈ θ² [rad²]: smooth, and blind to the sign of q."""
    dot = jnp.sum(q_Tx4 * q_ref_Tx4, axis=-1)
    return 4.0 * (1.0 - dot * dot)


def state_cost(s_Tx13, ref: Track, cost: MpcCost):
    """Per-step state terms of J: ``[T]`` (dimensionless)."""
    r, q, v, w = dynamics.split_state(s_Tx13)
    e_r = jnp.sum((r - ref.r) ** 2, axis=-1) / cost.position_m**2
    e_v = jnp.sum((rotations.rotate(q, v) - ref.v) ** 2, axis=-1) / cost.velocity_m_s**2
    e_q = attitude_error_sq(q, ref.q) / jnp.deg2rad(cost.attitude_deg) ** 2
    e_w = jnp.sum((w - ref.w) ** 2, axis=-1) / cost.rate_rad_s**2
    return e_r + e_v + e_q + e_w


def control_cost(u_TxC, u_last_C, u_trim_C, dt, cost: MpcCost):
    """Per-step control terms of J: effort about trim and stick rate, ``[T]`` (dimensionless)."""
    du = jnp.diff(jnp.concatenate([u_last_C[None], u_TxC]), axis=0) / dt
    return (jnp.sum((u_TxC - u_trim_C) ** 2, axis=-1) / cost.effort**2
            + jnp.sum(du**2, axis=-1) / cost.stick_rate_per_s**2)


def plan_cost(dyn, ctx, s, u_TxC, u_last_C, u_trim_C, ref: Track, dt, cost: MpcCost):
    """J of a plan (module docstring); ``ref`` holds the reference at t + 1 … t + T."""
    states = dyn.rollout(ctx, s, u_TxC)
    stage = state_cost(states, ref, cost)
    weights = jnp.ones_like(stage).at[-1].set(cost.terminal_weight)
    return jnp.mean(weights * stage) + jnp.mean(control_cost(u_TxC, u_last_C, u_trim_C, dt, cost))


# ----------------------------------------------------------------------------- the solver


def optimizer(solver: MpcSolver) -> optax.GradientTransformation:
    """Adam on the plan (step size in stick units)."""
    return optax.adam(solver.learning_rate, b1=solver.beta1, b2=solver.beta2)


def shift(a_TxC, steps: int = 1):
    """Drop the first ``steps`` rows and repeat the last: a plan (or its Adam moments) ``steps`` on."""
    return jnp.concatenate([a_TxC[steps:], jnp.repeat(a_TxC[-1:], steps, axis=0)])


def shift_state(opt_state, plan_shape, steps: int = 1):
    """Adam's moments shifted with the plan; the step count is kept."""
    return jax.tree.map(lambda a: shift(a, steps) if a.shape == plan_shape else a, opt_state)


@dataclasses.dataclass(frozen=True)
class Problem:
    """One solve's fixed data, bundled so the solver's signature stays short."""

    ctx: object  # the dynamics' context (window or hidden states)
    s: jnp.ndarray  # [13] the observed state now
    u_last: jnp.ndarray  # [C] the control applied last
    ref: Track  # the reference at t + 1 … t + T


jax.tree_util.register_dataclass(Problem, data_fields=["ctx", "s", "u_last", "ref"], meta_fields=[])


# ----------------------------------------------------------------------------- where the sticks may go


@struct.dataclass
class StickBounds:
    """The plan's feasible set: the box ``lo ≤ u ≤ hi`` per channel and, unless ``rate`` is None, ``|u̇| ≤ rate``.

    The stick box [−1, 1] with no rate limit is the plain controller. Bounds from a
    model's training data (:func:`helijax.mpc.guards.data_bounds`) keep the plan where
    the model was fitted: a controller that may move a stick from −1 to 1 in one
    step drives u̇ to 100/s at 50 Hz, where the pilot's data has a few per second.
    """

    lo: jnp.ndarray  # [C] stick units
    hi: jnp.ndarray  # [C] stick units
    rate: jnp.ndarray | None = None  # [C] 1/s, the largest |u̇| (backward difference at the model rate)


def stick_box(num_controls: int) -> StickBounds:
    """The simulator's stick box [−1, 1], no rate limit."""
    return StickBounds(lo=-jnp.ones(num_controls), hi=jnp.ones(num_controls))


def project(u_TxC, u_last_C, bounds: StickBounds, dt):
    """The plan made feasible: clipped to the box, then each step's change cut to ``rate · dt`` (from ``u_last``).

    Clipping each step toward its predecessor keeps the box (both ends lie in it), so one pass suffices.
    """
    u = jnp.clip(u_TxC, bounds.lo, bounds.hi)
    if bounds.rate is None:
        return u
    step = bounds.rate * dt

    def body(prev, uk):
        uk = jnp.clip(uk, prev - step, prev + step)
        return uk, uk

    return jax.lax.scan(body, u_last_C, u)[1]


def solve(dyn, problem: Problem, plan_TxC, opt_state, iterations, u_trim_C, dt, cost: MpcCost, solver: MpcSolver,
          bounds: StickBounds | None = None):
    """``iterations`` projected Adam steps on J from the warm start ``plan_TxC``: ``-> (plan, opt_state, J)``.

    ``iterations`` may be traced (the first solve of an episode runs more). J is
    the cost of the plan before the last step (no extra rollout to score it).
    Each step is projected onto ``bounds`` (default: the stick box).
    """
    opt = optimizer(solver)
    bounds = stick_box(plan_TxC.shape[-1]) if bounds is None else bounds

    def j(u):
        return plan_cost(dyn, problem.ctx, problem.s, u, problem.u_last, u_trim_C, problem.ref, dt, cost)

    def body(_, carry):
        u, state, _ = carry
        value, g = jax.value_and_grad(j)(u)
        # A non-finite gradient (a model driven far outside its data) leaves the plan where it is.
        g = jnp.where(jnp.all(jnp.isfinite(g)), g, 0.0)
        step, state = opt.update(g, state, u)
        return project(optax.apply_updates(u, step), problem.u_last, bounds, dt), state, value

    return jax.lax.fori_loop(0, iterations, body, (plan_TxC, opt_state, jnp.zeros((), plan_TxC.dtype)))
