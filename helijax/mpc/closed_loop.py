"""Closed-loop flights: a policy (MPC with a model, or fixed sticks) flies the plant along a task's reference.

Every ``replan`` control steps the policy reads the *observed* state (the onboard
EKF's estimate, :func:`helijax.mpc.plant.observe`) and chooses a plan of sticks;
the plant flies the plan's next ``replan`` controls one control interval at a
time (its own substeps, gusts, sensors and filter inside), the policy's model
context taking each observed sample in, and the flight is checked against the
:class:`~helijax.configs.MpcEnvelope` on the *true* state. A flight that leaves it
is stopped there (its state frozen, flagged) — no NaN reaches a table. All flights
of a batch (tasks × seeds) run as one jitted ``vmap`` of a ``lax.scan`` over
solves, so a model compiles once for every task.

Axis legend: E flights, N control steps, K = N / replan solves, T horizon steps,
C controls, I plant intervals per control step.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from helijax import dynamics, rotations
from helijax.configs import MpcCost, MpcEnvelope, MpcSolver
from helijax.mpc import controller, plant
from helijax.mpc.tasks import Track

# ----------------------------------------------------------------------------- policies


@struct.dataclass
class FixedSticks:
    """An open-loop baseline: the same sticks at every step (zero stick, or the hover-trim sticks)."""

    u: jnp.ndarray  # [C]

    def init(self, plant0, s0, u_trim_C, horizon: int):
        del plant0, s0, u_trim_C, horizon
        return ()

    def act(self, pstate, s, ref: Track, first):
        del s, first
        return jnp.broadcast_to(self.u, (ref.r.shape[0], self.u.shape[0])), pstate, jnp.zeros(())

    def observe(self, pstate, s, u_C, plant_next):
        del s, u_C, plant_next
        return pstate

    def advance(self, pstate, steps: int):
        del steps
        return pstate


@struct.dataclass
class Mpc:
    """Receding-horizon gradient shooting (:mod:`helijax.mpc.controller`) with a model ``dyn``."""

    dyn: object  # LearnedDynamics or plant.SimulatorDynamics
    u_trim: jnp.ndarray  # [C] hover-trim sticks (the effort term's zero and the cold start)
    dt: float = struct.field(pytree_node=False)  # s, control interval
    cost: MpcCost = struct.field(pytree_node=False)
    solver: MpcSolver = struct.field(pytree_node=False)
    bounds: controller.StickBounds | None = None  # where the plan may go (None: the stick box [−1, 1])

    def init(self, plant0, s0, u_trim_C, horizon: int):
        plan = jnp.tile(u_trim_C, (horizon, 1))
        ctx = self.dyn.init_context(s0, u_trim_C, plant0)
        return ctx, plan, controller.optimizer(self.solver).init(plan), u_trim_C

    def act(self, pstate, s, ref: Track, first):
        """One solve from the observed state ``s``: ``(plan [T, C], pstate, J)``."""
        ctx, plan, opt_state, u_last = pstate
        iters = jnp.where(first, self.solver.first_iterations, self.solver.iterations)
        problem = controller.Problem(ctx=ctx, s=s, u_last=u_last, ref=ref)
        plan, opt_state, j = controller.solve(self.dyn, problem, plan, opt_state, iters, self.u_trim, self.dt,
                                              self.cost, self.solver, self.bounds)
        return plan, (ctx, plan, opt_state, u_last), j

    def observe(self, pstate, s, u_C, plant_next):
        """After flying ``u_C`` from the observed ``s``: the model context takes the sample in."""
        ctx, plan, opt_state, u_last = pstate
        del u_last
        return self.dyn.observe(ctx, s, u_C, plant_next), plan, opt_state, u_C

    def advance(self, pstate, steps: int):
        """The next solve starts from this plan ``steps`` on (warm start), Adam's moments with it."""
        ctx, plan, opt_state, u_last = pstate
        return ctx, controller.shift(plan, steps), controller.shift_state(opt_state, plan.shape, steps), u_last


# ----------------------------------------------------------------------------- the envelope


def tracking_errors(s, ref_r, ref_q):
    """``(position error [m], attitude error [rad])`` of a state against the reference sample."""
    r, q, _, _ = dynamics.split_state(s)
    return jnp.linalg.norm(r - ref_r, axis=-1), rotations.angle_between(q, ref_q)


def inside(pl: plant.Plant, ref_r, ref_q, envelope: MpcEnvelope, vp):
    """True while the (true) flight is finite, on its task and inside the speed, rate and rotor-speed limits."""
    s = plant.truth(pl)
    _, _, v, w = dynamics.split_state(s)
    pos_err, att_err = tracking_errors(s, ref_r, ref_q)
    lo, hi = envelope.rotor_speed_range
    omega = plant.rotor_speed_ratio(pl, vp)
    return (jnp.all(jnp.isfinite(s)) & (pos_err <= envelope.max_position_error_m)
            & (att_err <= jnp.deg2rad(envelope.max_attitude_error_deg))
            & (jnp.linalg.norm(v) <= envelope.max_speed_m_s) & (jnp.linalg.norm(w) <= envelope.max_rate_rad_s)
            & (omega >= lo) & (omega <= hi))


# ----------------------------------------------------------------------------- one flight


@dataclasses.dataclass(frozen=True)
class Setup:
    """Everything static about a batch of flights (it shapes the compiled loop)."""

    steps: int  # N, control steps flown (a multiple of replan)
    horizon: int  # T, the plan's length in control steps
    replan: int  # control steps per solve (1: replan every step)
    timing: plant.PlantTiming
    envelope: MpcEnvelope
    estimate: bool = True  # the controller sees the onboard EKF's estimate (False: the true state, an ablation)


def _seen(pl, setup: Setup):
    return plant.observe(pl) if setup.estimate else plant.truth(pl)


def _ref_slice(tr: Track, start, length: int) -> Track:
    return jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, length), tr)


def _fly(policy, pl0, tr: Track, noise, gust_scale, u_trim_C, vp, setup: Setup):
    """One flight: ``(true states [N + 1, 13], sticks [N, C], alive [N + 1], plan cost [K])``."""
    s0 = _seen(pl0, setup)
    pstate0 = policy.init(pl0, s0, u_trim_C, setup.horizon)
    k_steps = setup.steps // setup.replan
    noise_KxR = jax.tree.map(lambda a: a.reshape(k_steps, setup.replan, *a.shape[1:]), noise)

    def control_step(carry, xs):
        pl, pstate, alive = carry
        t, u, nz = xs
        s = _seen(pl, setup)
        pl_new = plant.step(pl, u, nz, vp, setup.timing, gust_scale)
        ok = alive & inside(pl_new, tr.r[t + 1], tr.q[t + 1], setup.envelope, vp)
        # A lost flight is frozen, not NaN: it keeps its last good state.
        pl = jax.tree.map(lambda new, old: jnp.where(ok, new, old), pl_new, pl)
        pstate = policy.observe(pstate, s, u, pl)
        return (pl, pstate, ok), (plant.truth(pl), ok)

    def solve_step(carry, xs):
        pl, pstate, alive = carry
        k, nz = xs
        t0 = k * setup.replan
        plan, pstate, j = policy.act(pstate, _seen(pl, setup), _ref_slice(tr, t0 + 1, setup.horizon), k == 0)
        u_R = plan[:setup.replan]
        (pl, pstate, alive), (s_R, ok_R) = jax.lax.scan(control_step, (pl, pstate, alive),
                                                        (t0 + jnp.arange(setup.replan), u_R, nz))
        return (pl, policy.advance(pstate, setup.replan), alive), (s_R, u_R, ok_R, j)

    alive0 = inside(pl0, tr.r[0], tr.q[0], setup.envelope, vp)
    _, (s_K, u_K, ok_K, j_K) = jax.lax.scan(solve_step, (pl0, pstate0, alive0), (jnp.arange(k_steps), noise_KxR))
    flat = lambda a: a.reshape(setup.steps, *a.shape[2:])  # noqa: E731
    return (jnp.concatenate([plant.truth(pl0)[None], flat(s_K)]), flat(u_K),
            jnp.concatenate([alive0[None], flat(ok_K)]), j_K)


@functools.partial(jax.jit, static_argnames=("setup",))
def fly_batch(policy, pl0_E, tr_E: Track, noise_E, gust_scale_E, u_trim_C, vp, setup: Setup):
    """Every flight of a batch at once (``vmap`` over E of :func:`_fly`); the policy is shared."""
    one = functools.partial(_fly, policy, u_trim_C=u_trim_C, vp=vp, setup=setup)
    return jax.vmap(one)(pl0_E, tr_E, noise_E, gust_scale_E)


@dataclasses.dataclass(frozen=True)
class Flights:
    """A batch of closed-loop flights as NumPy arrays (flight e of task ``task[e]``)."""

    states: np.ndarray  # [E, N + 1, 13] true states
    sticks: np.ndarray  # [E, N, C]
    alive: np.ndarray  # [E, N + 1] bool, inside the envelope at that step
    plan_cost: np.ndarray  # [E, K] J of each solve (0 for fixed sticks)
    track: Track  # [E, N + T + 1, ...] references (NumPy leaves)
    dt: float  # s, control interval
    wall_s: float  # s, the jitted batch (compile included)

    def errors(self) -> tuple[np.ndarray, np.ndarray]:
        """Position [m] and attitude [deg] tracking errors ``[E, N + 1]``."""
        n = self.states.shape[1]
        r, q = self.track.r[:, :n], self.track.q[:, :n]
        pos, att = tracking_errors(jnp.asarray(self.states), jnp.asarray(r), jnp.asarray(q))
        return np.asarray(pos), np.degrees(np.asarray(att))
