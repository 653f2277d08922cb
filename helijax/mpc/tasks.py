"""Tasks: what the controller is asked to fly, as full-state references on the control grid.

A task (:class:`~helijax.configs.MpcTask`) names a reference: ``"hold"`` (a fixed
hover point and heading) or a family of the paper's maneuver library
(:mod:`helijax.sim.maneuvers`: ``flips``, ``rolls``, ``tictocs``, ``funnels``,
``loops``, ...), drawn per seed as the data generator draws a part (32 uniforms,
a start altitude of 30–45 m and a heading; a task may narrow some uniforms to
fly the family at the aggressive end of its range).

The reference is not the library's profile itself but the data generator's pilot
*flying* it (:func:`helijax.mpc.plant.pilot_flight`: calm air, true state, no
stick noise, after a warm-up): position, velocity, attitude and body rates of a
trajectory the vehicle has actually flown. So every reference is flyable and its
parts agree with each other (a loop's attitude is the one the loop's thrust needs,
a flip rotates the body), and the ideal controller can track all of it at once
instead of trading attitude against position on an inconsistent reference (the
cause of the old table's 37.8° ideal loop attitude). The controlled flight starts
exactly on the reference, hidden states included.

Axis legend: N reference samples on the control grid (episode + horizon + 1),
L samples of the pilot's 100 Hz flight, E episodes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from helijax import rotations
from helijax.configs import MpcTask
from helijax.errors import HelijaxError
from helijax.mpc import plant
from helijax.sim import maneuvers, pilot

HOLD = "hold"
ALTITUDE_M = (30.0, 45.0)  # start altitude range of the data generator's parts, m


@struct.dataclass
class Track:
    """A full-state reference on the control grid (sample k at time k · dt)."""

    r: jnp.ndarray  # [N, 3] m, world NED position
    v: jnp.ndarray  # [N, 3] m/s, world velocity
    q: jnp.ndarray  # [N, 4] body→world attitude, sign-continuous
    w: jnp.ndarray  # [N, 3] rad/s, body rates
    u: jnp.ndarray  # [N, 4] the pilot's sticks that flew it (diagnostics; no controller reads them)


def check_task(task: MpcTask) -> MpcTask:
    """Refuse a task whose reference is neither ``hold`` nor a maneuver family, or whose uniforms are malformed."""
    if task.reference != HOLD and task.reference not in maneuvers.NAMES:
        raise HelijaxError(f"task {task.name}: unknown reference {task.reference!r}; choose {HOLD!r} or one of "
                           f"{', '.join(maneuvers.NAMES)}")
    for i, lo, hi in task.prm_ranges:
        if not (0 <= i < maneuvers.NUM_PRM and 0.0 <= lo <= hi <= 1.0):
            raise HelijaxError(f"task {task.name}: uniform range ({i}, {lo}, {hi}) must have 0 <= index < "
                               f"{maneuvers.NUM_PRM} and 0 <= lo <= hi <= 1")
    return task


def _draw(key, lo_P, hi_P):
    """Per-seed maneuver parameters (uniform in [lo, hi] each) and base (altitude [m], heading [rad])."""
    k_prm, k_alt, k_yaw = jax.random.split(key, 3)
    prm = lo_P + (hi_P - lo_P) * jax.random.uniform(k_prm, (maneuvers.NUM_PRM,))
    base = jnp.stack([jax.random.uniform(k_alt, (), minval=ALTITUDE_M[0], maxval=ALTITUDE_M[1]),
                      jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)])
    return prm, base


def prm_bounds(task: MpcTask) -> tuple[np.ndarray, np.ndarray]:
    """The task's uniform ranges as ``(lo [P], hi [P])`` (``[0, 1]`` where it narrows none)."""
    lo, hi = np.zeros(maneuvers.NUM_PRM, np.float32), np.ones(maneuvers.NUM_PRM, np.float32)
    for i, a, b in task.prm_ranges:
        lo[i], hi[i] = a, b
    return lo, hi


def _hold(t_L, base):
    """A fixed hover point and heading as a maneuver-style reference."""
    z = jnp.zeros_like(t_L)
    pos = jnp.broadcast_to(jnp.stack([0.0, 0.0, -base[0]]), (t_L.shape[0], 3))
    return pilot.Reference(pos=pos, vel=jnp.zeros_like(pos), acc=jnp.zeros_like(pos), yaw=z + base[1], yaw_rate=z,
                           inverted=z, keep_lateral=z, pitch_w=z, pitch=z, pitch_rate=z, rate_w=z,
                           rate=jnp.zeros_like(pos), thrust_w=z, thrust=z, ground=z)


def _sign_continuous(q_Nx4):
    """Flip signs so consecutive quaternions lie in one hemisphere (q ≡ −q)."""
    dots = jnp.sum(q_Nx4[1:] * q_Nx4[:-1], axis=-1)
    flips = jnp.concatenate([jnp.zeros(1), jnp.cumsum(jnp.where(dots < 0, 1.0, 0.0))])
    return jnp.where((jnp.mod(flips, 2.0) == 1.0)[:, None], -q_Nx4, q_Nx4)


def flown(key, maneuver, lo_P, hi_P, upright, num_samples: int, stride: int, warmup: int, vp):
    """One seed's flown reference: ``(Track [N], start VehicleState, departed)``.

    ``maneuver``: a family index of :data:`helijax.sim.maneuvers.NAMES`, or −1 for a hold
    (traced, like the ranges and ``upright``, so every task shares one compile). The
    pilot flies ``warmup`` 100 Hz samples before t = 0 (hidden states settle into the
    maneuver, as in the data) and the rest; the control grid takes every ``stride``-th.
    """
    prm, base = _draw(key, lo_P, hi_P)
    t_L = (jnp.arange(warmup + (num_samples - 1) * stride + 1) - warmup) * plant.LOG_DT
    lib = maneuvers.references(jnp.maximum(maneuver, 0), t_L, prm, base, geometry=(vp.radius, vp.hub_height))
    ref = jax.tree.map(lambda h, m: jnp.where(maneuver < 0, h, m), _hold(t_L, base), lib)
    ref = ref.replace(inverted=jnp.where(upright, 0.0, ref.inverted))
    s_L, hidden_L, u_L = plant.pilot_flight(ref, vp)
    bad = plant.departed(s_L[warmup:], jax.tree.map(lambda a: a[warmup:], hidden_L), vp)
    pick = lambda a: a[warmup::stride]  # noqa: E731
    s_N = pick(s_L)
    q = _sign_continuous(s_N[:, 3:7])
    tr = Track(r=s_N[:, :3], v=rotations.rotate(q, s_N[:, 7:10]), q=q, w=s_N[:, 10:13], u=pick(u_L))
    y0 = plant.vehicle.VehicleState(s=s_L[warmup], hidden=jax.tree.map(lambda a: a[warmup], hidden_L))
    return tr, y0, bad


@functools.partial(jax.jit, static_argnames=("num_samples", "stride", "warmup"))
def _flown_batch(keys_E, maneuver_E, lo_ExP, hi_ExP, upright_E, num_samples, stride, warmup, vp):
    one = functools.partial(flown, num_samples=num_samples, stride=stride, warmup=warmup, vp=vp)
    return jax.vmap(one)(keys_E, maneuver_E, lo_ExP, hi_ExP, upright_E)


def task_tracks(chosen, keys, seeds: int, num_samples: int, rate_hz: float, warmup_s: float, vp):
    """``seeds`` flown references of each task of ``chosen`` (its key in ``keys``): ``(Track [E, N, ...], starts [E])``,
    task by task (E = tasks × seeds).

    A draw whose flight leaves the data generator's envelope is replaced by the next
    one (the generator discards such parts too); all candidates (twice the seeds) of
    every task are flown in one batch, one compile.
    """
    for task in chosen:
        check_task(task)
    stride = int(round(1.0 / (plant.LOG_DT * rate_hz)))
    warmup = int(round(warmup_s / plant.LOG_DT))
    cand = 2 * seeds
    keys_E = jnp.concatenate([jax.random.split(k, cand) for k in keys])
    maneuver = np.repeat([-1 if t.reference == HOLD else maneuvers.NAMES.index(t.reference) for t in chosen], cand)
    bounds = [prm_bounds(t) for t in chosen]
    lo = np.repeat(np.stack([b[0] for b in bounds]), cand, axis=0)
    hi = np.repeat(np.stack([b[1] for b in bounds]), cand, axis=0)
    upright = np.repeat([t.upright for t in chosen], cand)
    tr, y0, bad = _flown_batch(keys_E, jnp.asarray(maneuver, jnp.int32), jnp.asarray(lo), jnp.asarray(hi),
                               jnp.asarray(upright), num_samples, stride, warmup, vp)
    bad = np.asarray(bad).reshape(len(chosen), cand)
    keep = []
    for k, task in enumerate(chosen):
        ok = np.flatnonzero(~bad[k])[:seeds]
        if ok.size < seeds:
            raise HelijaxError(f"task {task.name}: only {ok.size} of {cand} drawn references stay inside the "
                               f"envelope; fewer seeds or a gentler task")
        keep.append(k * cand + ok)
    keep = np.concatenate(keep)
    take = lambda a: a[keep]  # noqa: E731
    return jax.tree.map(take, tr), jax.tree.map(take, y0)
