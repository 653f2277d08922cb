"""One trajectory pipeline: any logged flight -> :class:`~helijax.data.dataset.Parts` (paper Section V-A).

An importer is a front end: it parses its files and calls :func:`from_trajectory`
with the logged arrays on their own clocks. The pipeline then

1. checks the arrays (:func:`check_trajectory`; every problem names its row);
2. drops the start the vehicle spent at rest or on the ground
   (:func:`start_index`: ``config.start`` is ``auto``, ``ground`` or ``airborne``);
3. holds controls logged on their own clock onto the state clock (zero-order
   hold, causal: :func:`hold_controls`) and marks states whose held control is
   too old invalid;
4. splits at time gaps and invalid rows instead of interpolating across them
   (:func:`segments`);
5. checks the frames of v and ω against the data (:func:`frame_evidence`) and
   converts them explicitly to body axes (:func:`to_body`);
6. computes f̃ at the log rate with the Eq. 1 inverse on each continuous
   segment, filters and decimates with the shared
   :func:`helijax.data.pipeline.resample`, and cuts parts (:func:`part_slices`).

:func:`join_flights` (:func:`stack_flights`) joins several flights into one
``Parts``; every flight gets a :class:`FlightReport` (the same fields for every
importer) and :class:`ImportReport` sums them up.

Axis legend: N rows of the state log, M rows of the control log, C control
channels, T samples of a continuous segment, P parts, K stacked columns.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from helijax import dynamics, rotations
from helijax.configs import PROTOCOL
from helijax.data import consistency, pipeline
from helijax.data.dataset import ARRAY_FIELDS, Parts, default_control_names, field_size
from helijax.errors import HelijaxError

FRAMES = ("world", "body", "auto")
START_RULES = ("auto", "ground", "airborne")
CLOCK_TOL_S = 1e-6  # s, timestamps closer than this are the same instant (ASCII and grid rounding)
MIN_DIFF_ROWS = 3  # rows a segment needs for the centred differences of Eq. 1's inverse
MIN_EVIDENCE_ROWS = 10  # rows a segment needs to take part in the frame check
# No logged value of a flight (m, m/s, rad/s, stick units, s) is this large; below it every product f̃
# forms from two values (ω × v, C12ᵀ g) stays far inside float32 (1e30 ≪ 3.4e38), while 1e300 -- finite in
# float64 -- is inf once stored as float32. Larger values are bad rows, named by their line.
MAX_ABS_VALUE = 1e15
# s, the shortest part kept from a segment's tail (a shorter tail is dropped and reported). A part must
# serve every use the study makes of one: the horizon sweep's longest history (1 s) and a 2 s rollout
# after the paper's 0.5 s history (2.5 s); at H = 0.5 s and 50 Hz a 3 s part gives 125 one-step examples
# for 25 samples of history. Remainders of the filter warm-up (9.84 s of a 10 s multiple) are kept.
MIN_PART_S = 3.0


class TrajectoryError(HelijaxError, ValueError):
    """A trajectory that breaks the pipeline's rules; the message names the row (``where: problem``)."""


@dataclasses.dataclass(frozen=True)
class TrajectoryConfig:
    """Every threshold of the pipeline, with units; override with ``dataclasses.replace``.

    The defaults are the Stanford helicopter protocol (data_specs/stanford.md),
    which is also the common convention of autopilot logs: NED velocity and
    body (gyro) rates.
    """

    state_rate_hz: float = 100.0  # Hz, nominal state clock; f̃ is computed at this rate (Stanford: 100 Hz)
    gap_threshold_s: float = 0.015  # s, a state time step longer than this splits (1.5 steps: any lost sample)
    control_max_age_s: float = 0.1  # s, a held control older than this marks the state invalid (radio gap)
    controls_cover_tol_s: float = 0.05  # s, controls may start/end this much inside the used state span
    quat_norm_tol: float = 0.01  # |‖q‖ − 1| above this is a bad row (ASCII rounding is far below)
    velocity_frame: str = "world"  # frame of the logged v: world (NED) | body | auto (follow the evidence)
    rate_frame: str = "body"  # frame of the logged ω: body (Eq. 1, a gyro's) | world | auto
    frame_ratio: float = 2.0  # evidence for the other frame must fit this many times better to warn/choose
    # The kinematic checks (helijax.data.consistency): ṙ against v and q̇ against ω on the kept rows. Good logs
    # give residuals of 0.001-0.05 (data_specs/logs.md); a unit or frame mislabel gives 0.3-3.
    consistency_max_residual: float = 0.2  # relative residual above which a log is refused as inconsistent
    consistency_good_residual: float = 0.05  # a named cause (frame, unit) must fit this well; --frames auto too
    consistency_scale_tol: float = 0.08  # a best-fit factor further than this (relative) from 1 is a unit error:
    # the closest unit pairs differ by 9.7 % (km/h vs ft/s) and 15 % (kn vs mph); a 5 Hz attitude stream
    # interpolated onto the clock reads 4.7 % off
    consistency_baseline_s: float = 0.1  # s, r and q are differenced over windows this long (noise / length)
    min_log_rate_hz: float = 0.5  # Hz, a logged quantity sampled slower than this: its time unit is wrong
    max_log_rate_hz: float = 20000.0  # Hz, faster than any flight log's states: its time unit is wrong
    accept_inconsistent: bool = False  # import a log that fails the checks anyway (recorded in the report)
    # Start rule (data_specs/stanford.md): "auto" drops a leading stretch only where the vehicle is
    # demonstrably at rest, so a log that starts in the air (or hovering) keeps its start; "ground" is the
    # Stanford protocol (idle, then a take-off rule); "airborne" drops nothing.
    start: str = "auto"
    # auto: at rest = |v|, |ω| at sensor-noise level and r constant, from the first valid row, for >= rest_min_s.
    rest_min_s: float = 1.0  # s, shorter still stretches are kept (a moment of stillness proves nothing)
    rest_speed_mps: float = 0.1  # m/s, |v| at rest: a few times the noise of a smoothed velocity, 1/3 of take-off
    rest_rate_radps: float = 0.1  # rad/s (5.7 °/s), |ω| at rest: a few times gyro noise and vibration
    rest_position_m: float = 0.1  # m, r stays this close to the stretch's first position (1/3 of take-off height)
    # ground: the Stanford logs' documented start (>= 10 s on the ground at idle), then a take-off rule.
    idle_skip_s: float = 10.0  # s, always dropped at the start of a flight (ground, idle)
    ground_window_s: float = 5.0  # s, the first seconds whose median z is the ground level
    takeoff_height_m: float = 0.3  # m, above ground level -> airborne
    takeoff_speed_mps: float = 0.3  # m/s, speed above this -> airborne


@dataclasses.dataclass(frozen=True)
class RowNames:
    """How messages name a row of the state log (``state(i)``) and of the control log (``control(j)``)."""

    state: Callable[[int], str]
    control: Callable[[int], str]

    @classmethod
    def numbered(cls, source: str) -> "RowNames":
        return cls(lambda i: f"{source}: state row {i}", lambda j: f"{source}: control row {j}")


def _setting(names: Mapping[str, str], key: str) -> str:
    """How a front end names a setting in messages (a CLI flag), else the config field's own name."""
    return names.get(key, key)


# --------------------------------------------------------------------------- jitted numpy helpers


_JITTED: dict = {}


def _pad_rows(x, n):
    """Pad axis 0 to ``n`` rows: first a quadratic extrapolation, then repeats of it.

    The extrapolated row makes a centred difference at the last real row equal
    to the one-sided second-order formula of :func:`dynamics.central_difference`,
    so padded calls give the unpadded result exactly (up to rounding).
    """
    x = np.asarray(x, np.float64)
    if x.shape[0] >= 3:
        extra = 3.0 * x[-1] - 3.0 * x[-2] + x[-3]
    else:
        extra = x[-1]
    pad = np.broadcast_to(extra, (n - x.shape[0],) + x.shape[1:])
    return np.concatenate([x, pad], axis=0)


def bucketed(fn, *arrays, **static):
    """``fn(*arrays)`` jitted on rows padded to a power of two: few shapes, so few compilations.

    Per-row maths ignores the padding; centred differences are kept exact by :func:`_pad_rows`.
    NumPy in, float64 NumPy out.
    """
    T = np.asarray(arrays[0]).shape[0]
    n = max(1024, 1 << int(np.ceil(np.log2(T + 1))))
    key = (fn, tuple(sorted(static.items())))
    if key not in _JITTED:
        _JITTED[key] = jax.jit(lambda *a: fn(*a, **static))
    out = _JITTED[key](*(jnp.asarray(_pad_rows(a, n)) for a in arrays))
    return jax.tree.map(lambda y: np.asarray(y, np.float64)[:T], out)


def central(x_TK, dt):
    """Centred differences along rows (:func:`dynamics.central_difference`), NumPy in and out."""
    return bucketed(dynamics.central_difference, x_TK, dt=float(dt))


def rotate_rows(q_T4, a_T3):
    """World coordinates ``C12(q) a`` of body vectors, row by row (Eq. 1's C12)."""
    return bucketed(rotations.rotate, q_T4, a_T3)


def rotate_rows_inverse(q_T4, a_T3):
    """Body coordinates ``C12(q)ᵀ a`` of world vectors, row by row."""
    return bucketed(rotations.rotate_inverse, q_T4, a_T3)


def continuous_quaternions(q_T4):
    """Signs flipped so consecutive quaternions lie in one hemisphere (q ≡ −q)."""
    return pipeline.continuous_sign(np.asarray(q_T4, np.float64)[None])[0]


# --------------------------------------------------------------------------- frames


def _rel_rms(a, b):
    """``median ‖a − b‖ / median ‖b‖`` over rows: 0 is a perfect fit, about 1 or more no fit.

    Medians, not means, so that a few outliers (a spike at a seam, a bad
    smoother sample) cannot outvote the bulk of the flight.
    """
    num = np.median(np.linalg.norm(a - b, axis=-1))
    return float(num / max(np.median(np.linalg.norm(b, axis=-1)), 1e-12))


def frame_evidence(q_T4, r_T3, v_T3, w_T3, a_T3, dt) -> dict:
    """Relative residuals of each frame hypothesis on one continuous segment (0 = exact fit).

    * ``v_world``/``v_body``: ṙ (centred differences) against v read as world,
      or as body rotated by C12 (Eq. 1, first row).
    * ``a_world``/``a_body`` (when an acceleration log ``a_T3`` is given): d/dt
      of the world velocity (under the better v hypothesis) against ``a`` read
      as world, or as body.
    * ``w_body``/``w_world``: q̇ against ½ q ⊗ [0, ω] (body rates, Eq. 1) or
      ½ [0, ω] ⊗ q (world rates).
    """
    q = continuous_quaternions(q_T4)
    r_dot = central(r_T3, dt)
    v_as_world = {"world": np.asarray(v_T3, np.float64), "body": rotate_rows(q, v_T3)}
    ev = {f"v_{k}": _rel_rms(vw, r_dot) for k, vw in v_as_world.items()}
    if a_T3 is not None:
        best = "world" if ev["v_world"] <= ev["v_body"] else "body"
        acc = central(v_as_world[best], dt)
        ev["a_world"] = _rel_rms(np.asarray(a_T3, np.float64), acc)
        ev["a_body"] = _rel_rms(rotate_rows(q, a_T3), acc)
    q_dot = central(q, dt)
    w0 = np.concatenate([np.zeros_like(np.asarray(w_T3)[:, :1]), w_T3], axis=1)
    ev["w_body"] = _rel_rms(0.5 * bucketed(rotations.multiply, q, w0), q_dot)
    ev["w_world"] = _rel_rms(0.5 * bucketed(rotations.multiply, w0, q), q_dot)
    return ev


def choose_frame(kind: str, setting: str, evidence: dict, ratio: float,
                 names: Mapping[str, str] = {}, max_residual: float = np.inf) -> tuple[str, str]:  # noqa: B006
    """The frame to use for ``kind`` ('v' or 'w') and a warning when the evidence disagrees.

    A configured frame whose residual is above ``max_residual`` gets no warning here: the
    consistency check (:mod:`helijax.data.consistency`) refuses it with the cause and the fix.
    """
    fits = {f: evidence[f"{kind}_{f}"] for f in ("world", "body")}
    best = min(fits, key=fits.get)
    other = "body" if best == "world" else "world"
    decisive = fits[other] > ratio * fits[best]
    if setting == "auto":
        return best, ""
    if decisive and best != setting and fits[setting] <= max_residual:
        flag = _setting(names, "velocity_frame" if kind == "v" else "rate_frame")
        return setting, (f"evidence points to {best}-frame {kind} (residual {fits[best]:.3g} vs "
                         f"{fits[setting]:.3g} for {setting}); used {setting} as configured, rerun with {flag} {best}")
    return setting, ""


def to_body(q_T4, v_T3, w_T3, velocity_frame: str, rate_frame: str):
    """Explicit conversion of the logged v, ω to the body frame of Eq. 1 (v_b = C12ᵀ v_w)."""
    v = rotate_rows_inverse(q_T4, v_T3) if velocity_frame == "world" else np.asarray(v_T3, np.float64)
    w = rotate_rows_inverse(q_T4, w_T3) if rate_frame == "world" else np.asarray(w_T3, np.float64)
    return v, w


# --------------------------------------------------------------------------- time handling


def ground_start(t_N, z_N, v_N3, cfg: TrajectoryConfig) -> int:
    """First row after the ground start: after ``idle_skip_s``, the first sample off the ground.

    Ground level is the median z over the first ``ground_window_s`` (the
    vehicle sits at idle there); "off the ground" is height above it over
    ``takeoff_height_m`` or speed over ``takeoff_speed_mps`` (a norm, so the
    frame of v does not matter). Returns ``len(t_N)`` when the flight never
    leaves the ground.
    """
    rel = t_N - t_N[0]
    ground_z = np.median(z_N[rel <= cfg.ground_window_s])
    height = ground_z - z_N  # NED: z grows downwards
    speed = np.linalg.norm(v_N3, axis=1)
    off = (rel >= cfg.idle_skip_s) & ((height > cfg.takeoff_height_m) | (speed > cfg.takeoff_speed_mps))
    return int(np.argmax(off)) if off.any() else int(t_N.shape[0])


def rest_end(t_N, r_N3, v_N3, w_N3, valid_N, cfg: TrajectoryConfig) -> int:
    """End of the leading stretch at rest (the ``auto`` start rule): rows ``[0, k)`` are dropped.

    The stretch starts at the first valid row and lasts while |v| <= ``rest_speed_mps``,
    |ω| <= ``rest_rate_radps`` and r stays within ``rest_position_m`` of its first
    value (norms, so the frames do not matter). It counts only if it lasts
    ``rest_min_s``; otherwise, as for a log that starts moving, ``k = 0``.
    """
    N = t_N.shape[0]
    i0 = int(np.argmax(valid_N)) if np.any(valid_N) else N
    if i0 == N:
        return 0
    still = ((np.linalg.norm(v_N3[i0:], axis=1) <= cfg.rest_speed_mps)
             & (np.linalg.norm(w_N3[i0:], axis=1) <= cfg.rest_rate_radps)
             & (np.linalg.norm(r_N3[i0:] - r_N3[i0], axis=1) <= cfg.rest_position_m)
             & valid_N[i0:])
    k = i0 + (int(np.argmin(still)) if not still.all() else N - i0)
    lasted = t_N[k - 1] - t_N[i0] + 1.0 / cfg.state_rate_hz if k > i0 else 0.0
    return k if lasted >= cfg.rest_min_s - CLOCK_TOL_S else 0


def start_index(t_N, r_N3, v_N3, w_N3, valid_N, cfg: TrajectoryConfig) -> tuple[int, str]:
    """First modelled row under ``cfg.start``, and a note saying what was dropped and why."""
    N = t_N.shape[0]
    if cfg.start == "airborne":
        return 0, "airborne: nothing dropped"
    if cfg.start == "ground":
        k = ground_start(t_N, r_N3[:, 2], v_N3, cfg)
        rule = (f"idle {cfg.idle_skip_s:g} s, then height > {cfg.takeoff_height_m:g} m or speed > "
                f"{cfg.takeoff_speed_mps:g} m/s")
        if k == N:
            return k, f"ground: never left the ground ({rule})"
        return k, f"ground: {t_N[k] - t_N[0]:.2f} s until take-off ({rule})"
    k = rest_end(t_N, r_N3, v_N3, w_N3, valid_N, cfg)
    rule = (f"|v| <= {cfg.rest_speed_mps:g} m/s, |w| <= {cfg.rest_rate_radps:g} rad/s, r within "
            f"{cfg.rest_position_m:g} m for >= {cfg.rest_min_s:g} s")
    if k == 0:
        return 0, f"auto: not at rest at the start, nothing dropped ({rule})"
    return k, f"auto: at rest for the first {t_N[k - 1] - t_N[0] + 1.0 / cfg.state_rate_hz:.2f} s ({rule})" \
        + (" -- the whole log" if k == N else "")


def hold_controls(t_state_T, t_ctrl_M, u_MC):
    """Zero-order hold: the last control logged at or before each state time, and its age [s].

    A hold (not interpolation) so that no control logged after t is used at t.
    """
    idx = np.searchsorted(t_ctrl_M, np.asarray(t_state_T) + CLOCK_TOL_S, side="right") - 1
    safe = np.clip(idx, 0, None)
    age = np.where(idx >= 0, np.maximum(t_state_T - t_ctrl_M[safe], 0.0), np.inf)
    return u_MC[safe], age


def segments(t_N, valid_N, max_step_s) -> list[tuple[int, int]]:
    """Half-open ``(start, stop)`` runs of valid rows with no time step over ``max_step_s`` (none: ``[]``)."""
    valid_N = np.asarray(valid_N, bool)
    cont = np.zeros_like(valid_N)
    cont[1:] = valid_N[1:] & valid_N[:-1] & (np.diff(t_N) <= max_step_s)
    starts = np.flatnonzero(valid_N & ~cont)
    # a run ends at the first row after its start that does not continue it
    ends = np.flatnonzero(valid_N & ~np.append(cont[1:], False)) + 1
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def regrid(t_T, x_TK, dt):
    """Linear interpolation onto ``t0 + k·dt`` (removes timestamp jitter; gaps are already split)."""
    n = int(np.floor((t_T[-1] - t_T[0]) / dt + 1e-6)) + 1
    tg = t_T[0] + np.arange(n) * dt
    if n == len(t_T) and np.max(np.abs(t_T - tg)) < CLOCK_TOL_S:
        return t_T, x_TK  # already on the grid: keep the logged values exactly
    return tg, np.stack([np.interp(tg, t_T, x_TK[:, k]) for k in range(x_TK.shape[1])], axis=1)


def cover_controls(t_N, t_ctrl_M, lo: int, hi: int, cfg: TrajectoryConfig, where: RowNames,
                   trim: bool) -> tuple[int, int]:
    """The state rows ``[lo, hi)`` the controls cover; outside a tolerance it is an error unless ``trim``."""
    first_ok = t_N[lo] + cfg.controls_cover_tol_s
    last_ok = t_N[hi - 1] - max(cfg.controls_cover_tol_s, cfg.control_max_age_s)
    if t_ctrl_M[0] > first_ok and not trim:
        raise TrajectoryError(f"{where.control(0)}: controls start at t = {t_ctrl_M[0]:.3f} s, after the state data "
                              f"used starts at t = {t_N[lo]:.3f} s ({where.state(lo)})")
    if t_ctrl_M[-1] < last_ok and not trim:
        raise TrajectoryError(f"{where.control(len(t_ctrl_M) - 1)}: controls end at t = {t_ctrl_M[-1]:.3f} s, "
                              f"before the state data used ends at t = {t_N[hi - 1]:.3f} s ({where.state(hi - 1)})")
    new_lo = max(lo, int(np.searchsorted(t_N, t_ctrl_M[0])))
    new_hi = max(new_lo, min(hi, int(np.searchsorted(t_N, t_ctrl_M[-1] + cfg.control_max_age_s, side="right"))))
    return new_lo, new_hi


def part_slices(n: int, part_samples: int, min_samples: int) -> list[tuple[int, int]]:
    """Consecutive ``(start, stop)`` parts of ``part_samples`` in a segment of ``n`` samples.

    The tail after the last whole part is a shorter part when it has at least ``min_samples``.
    """
    k = n // part_samples
    out = [(i * part_samples, (i + 1) * part_samples) for i in range(k)]
    if n - k * part_samples >= max(min_samples, 1):
        out.append((k * part_samples, n))
    return out


# --------------------------------------------------------------------------- report

# Why state rows are not modelled, in the order a row is charged (the first that applies).
ROW_REASONS = ("start", "uncovered", "invalid", "stale_controls")
# Why samples of a continuous segment are not in a part.
SEGMENT_REASONS = ("short_segment", "warmup", "remainder")
DROP_REASONS = ROW_REASONS + SEGMENT_REASONS


@dataclasses.dataclass
class FlightReport:
    """What happened to one flight; the same fields for every importer (times in seconds).

    Seconds are counted in samples (rows × 1 / ``state_rate_hz``, output
    samples × 1 / ``rate_hz``), so gaps in the log count as neither kept nor
    dropped. ``dropped_s`` has every key of :data:`DROP_REASONS`:
    ``start`` ground/idle start, ``uncovered`` no control logged (trimmed),
    ``invalid`` marked invalid by the log, ``stale_controls`` held control
    older than ``control_max_age_s``, ``short_segment`` a segment too short to
    differentiate, ``warmup`` the anti-alias filter's warm-up, ``remainder`` a
    segment's tail shorter than ``min_part_s``.
    """

    name: str
    maneuver: str
    rows: int = 0  # state rows given (after any rows the front end skipped)
    control_rows: int = 0
    skipped: list = dataclasses.field(default_factory=list)  # (file, line, problem) of rows the front end dropped
    start_rule: str = ""  # auto | ground | airborne
    start_note: str = ""  # what the start rule dropped and why
    gaps: int = 0  # time steps over gap_threshold_s in the span used
    segments: int = 0  # continuous runs of valid rows
    segment_s: list = dataclasses.field(default_factory=list)  # the length [s] of each, before the filter warm-up
    parts: int = 0
    short_parts: int = 0  # of which shorter than part_s (a segment's tail of at least min_part_s)
    kept_s: float = 0.0  # seconds in parts
    dropped_s: dict = dataclasses.field(default_factory=lambda: {k: 0.0 for k in DROP_REASONS})
    evidence: dict = dataclasses.field(default_factory=dict)
    velocity_frame: str = ""
    rate_frame: str = ""
    warnings: list = dataclasses.field(default_factory=list)
    inconsistent: list = dataclasses.field(default_factory=list)  # failed kinematic checks, accepted on request
    control_names: list = dataclasses.field(default_factory=list)
    control_min: list = dataclasses.field(default_factory=list)
    control_max: list = dataclasses.field(default_factory=list)
    no_part_reason: str = ""  # why the flight gave no part ("" when it gave some); such a flight is skipped
    # Front ends that resample a log's own streams (messages, topics, CSV column groups) onto the state clock
    # say what they read: per stream its samples, rate and gaps on its own clock, and which log field gave
    # each quantity (units, frames, the control mapping). Empty for logs already on one clock (Stanford).
    inputs: dict = dataclasses.field(default_factory=dict)
    mapping: dict = dataclasses.field(default_factory=dict)

    def drops(self) -> str:
        """The nonzero drop reasons, e.g. ``start 12.0 s, warmup 0.2 s``."""
        text = ", ".join(f"{k.replace('_', ' ')} {s:.1f} s" for k, s in self.dropped_s.items() if s > 0)
        return text or "nothing"

    def line(self) -> str:
        """One line of the import summary for this flight."""
        why = f" -- skipped: {self.no_part_reason}" if self.no_part_reason else ""
        read = "".join(f"\n    read {k}: " + ", ".join(f"{n} {v:g}" if isinstance(v, float) else f"{n} {v}"
                                                     for n, v in s.items()) for k, s in self.inputs.items())
        mapped = "".join(f"\n    {k} <- {v}" for k, v in self.mapping.items())
        return (f"{self.name}: {self.parts} parts, kept {self.kept_s:.1f} s; dropped {self.drops()}{why}"
                f"\n    start {self.start_note}{read}{mapped}")


@dataclasses.dataclass
class ImportReport:
    """Summary of an import; ``to_dict`` is stored in the dataset's metadata."""

    src: str
    flights: list[FlightReport]
    rate_hz: float
    part_s: float
    min_part_s: float = MIN_PART_S

    def total(self, key: str):
        return sum(getattr(f, key) for f in self.flights)

    def dropped(self, reason: str) -> float:
        return sum(f.dropped_s[reason] for f in self.flights)

    @property
    def skipped(self) -> list:
        return [s for f in self.flights for s in f.skipped]

    def evidence(self) -> dict:
        """Median residual of each frame hypothesis over flights."""
        keys = sorted({k for f in self.flights for k in f.evidence})
        return {k: float(np.median([f.evidence[k] for f in self.flights if k in f.evidence])) for k in keys}

    def to_dict(self) -> dict:
        return {"src": self.src, "rate_hz": self.rate_hz, "part_s": self.part_s, "min_part_s": self.min_part_s,
                "flights": [dataclasses.asdict(f) for f in self.flights]}

    def summary(self) -> str:
        ev = ", ".join(f"{k}={v:.3g}" for k, v in self.evidence().items())
        drops = ", ".join(f"{k.replace('_', ' ')} {self.dropped(k):.1f} s" for k in DROP_REASONS)
        empty = sum(1 for f in self.flights if f.no_part_reason)
        lines = [
            f"flights: {len(self.flights)}" + (f" ({empty} gave no part and were skipped)" if empty else "")
            + f"   rows: states {self.total('rows')}, controls {self.total('control_rows')}",
            f"parts: {self.total('parts')} of {self.part_s:g} s at {self.rate_hz:g} Hz ({self.total('short_parts')} "
            f"shorter, >= {self.min_part_s:g} s), from {self.total('segments')} continuous segments "
            f"({self.total('gaps')} gaps split)",
            f"kept: {self.total('kept_s'):.1f} s   dropped: {drops}",
            f"skipped rows: {len(self.skipped)}"
            + "".join(f"\n  {f}:{ln}: {p}" for f, ln, p in self.skipped[:10])
            + (f"\n  ... and {len(self.skipped) - 10} more" if len(self.skipped) > 10 else ""),
            f"frame evidence (relative residual, median over flights; 0 = exact): {ev}",
            "frames used: " + ", ".join(sorted({f"v {f.velocity_frame}, ω {f.rate_frame}" for f in self.flights})),
            "per flight:",
        ]
        lines += [f"  {f.line()}" for f in self.flights]
        lines += [f"warning: {f.name}: {w}" for f in self.flights for w in f.warnings]
        return "\n".join(lines)


# --------------------------------------------------------------------------- checks


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def _require(ok: bool, key: str, value, what: str, names: Mapping[str, str]) -> None:
    if not ok:
        raise HelijaxError(f"{_setting(names, key)} must be {what}, got {value!r}")


# config fields that must be > 0 (every other number must be finite and >= 0)
_POSITIVE = ("state_rate_hz", "gap_threshold_s", "control_max_age_s", "frame_ratio", "consistency_max_residual",
             "consistency_good_residual", "consistency_scale_tol", "consistency_baseline_s", "min_log_rate_hz",
             "max_log_rate_hz")


def check_settings(rate_hz: float, part_s: float, min_part_s: float, config: TrajectoryConfig,
                   names: Mapping[str, str] = {}) -> None:  # noqa: B006 (read only)
    """Every setting in its domain, else :class:`HelijaxError` naming it (one line, exit 2), before any work.

    ``names`` maps a setting to the name a front end's users know it by (a CLI flag).
    """
    for key, allowed in (("velocity_frame", FRAMES), ("rate_frame", FRAMES), ("start", START_RULES)):
        _require(getattr(config, key) in allowed, key, getattr(config, key), f"one of {allowed}", names)
    for f in dataclasses.fields(TrajectoryConfig):
        value = getattr(config, f.name)
        if f.type == "float":
            x = _number(value)
            positive = f.name in _POSITIVE
            _require(np.isfinite(x) and (x > 0 if positive else x >= 0), f.name, value,
                     "a finite number " + ("> 0" if positive else ">= 0"), names)
    step = 1.0 / config.state_rate_hz
    _require(config.max_log_rate_hz > config.min_log_rate_hz, "max_log_rate_hz", config.max_log_rate_hz,
             f"above min_log_rate_hz ({config.min_log_rate_hz:g} Hz)", names)
    _require(isinstance(config.accept_inconsistent, bool), "accept_inconsistent", config.accept_inconsistent,
             "True or False", names)
    _require(config.gap_threshold_s > step, "gap_threshold_s", config.gap_threshold_s,
             f"longer than the {step:g} s state step (every step would be a gap)", names)
    rate, part, min_part = _number(rate_hz), _number(part_s), _number(min_part_s)
    _require(np.isfinite(rate) and rate > 0, "rate_hz", rate_hz, "a finite number of Hz > 0", names)
    factor = config.state_rate_hz / rate
    _require(factor >= 1 and abs(factor - round(factor)) <= 1e-6, "rate_hz", rate_hz,
             f"a whole divisor of the {config.state_rate_hz:g} Hz state rate (Hz)", names)
    _require(np.isfinite(part) and part > 0, "part_s", part_s, "a finite number of seconds > 0", names)
    n = part * rate
    _require(n >= 1 and abs(n - round(n)) <= 1e-6, "part_s", part_s,
             f"a whole number of samples at {rate:g} Hz (s)", names)
    _require(np.isfinite(min_part) and min_part >= 0, "min_part_s", min_part_s,
             "a finite number of seconds >= 0", names)


def _rows(name: str, a, n: int | None, k: int | None, source: str) -> np.ndarray:
    """``a`` as float64 ``[n]`` or ``[n, k]``; a shape error names the array."""
    a = np.asarray(a, np.float64)
    want_nd = 1 if k is None else 2
    if a.ndim != want_nd or (n is not None and a.shape[0] != n) or (k not in (None, -1) and a.shape[1] != k):
        shape = "[N]" if k is None else f"[N, {'C' if k == -1 else k}]"
        raise HelijaxError(f"{source}: '{name}' has shape {a.shape}, expected {shape} with N = {n}")
    return a


def _first_row_problem(bad_N, why: Callable[[int], str], label: Callable[[int], str]) -> None:
    if np.any(bad_N):
        i = int(np.argmax(bad_N))
        raise TrajectoryError(f"{label(i)}: {why(i)}")


def _check_clock(t_N, label: Callable[[int], str], what: str) -> None:
    """Timestamps finite and strictly increasing; the first row that is not names itself."""
    _first_row_problem(~np.isfinite(t_N), lambda i: f"{what} time is NaN/inf", label)
    step_bad = np.concatenate([[False], np.diff(t_N) <= 0])
    _first_row_problem(step_bad, lambda i: f"{what} time {t_N[i]:.6f} s does not increase "
                                           f"(previous row {t_N[i - 1]:.6f} s)", label)


def check_trajectory(t, r, q, v, w, u, control_times, valid, accel, where: RowNames, quat_norm_tol: float,
                     source: str):
    """Shapes, clocks and values of a trajectory; returns them as float64 arrays.

    Rows marked invalid (``valid[i]`` False) may hold anything except their
    time; every other row must be finite with a unit quaternion.
    """
    t = _rows("t", t, None, None, source)
    N = t.shape[0]
    r, v, w = (_rows(k, a, N, 3, source) for k, a in (("r", r), ("v", v), ("w", w)))
    q = _rows("q", q, N, 4, source)
    accel = None if accel is None else _rows("accel", accel, N, 3, source)
    valid = np.ones(N, bool) if valid is None else np.asarray(valid, bool).reshape(N)
    t_c = t if control_times is None else _rows("control_times", control_times, None, None, source)
    u = _rows("u", u, t_c.shape[0], -1, source)
    _check_clock(t, where.state, "state")
    if control_times is not None:
        _check_clock(t_c, where.control, "control")
    x_NK = np.concatenate([r, q, v, w] + ([] if accel is None else [accel]), axis=1)
    _first_row_problem(valid & ~np.isfinite(x_NK).all(axis=1), lambda i: "NaN/inf in the state", where.state)
    big = np.abs(x_NK) > MAX_ABS_VALUE
    _first_row_problem(valid & big.any(axis=1), lambda i: f"value {x_NK[i][big[i]][0]:.6g} is out of range "
                       f"(|x| > {MAX_ABS_VALUE:g})", where.state)
    norm = np.linalg.norm(q, axis=1)
    _first_row_problem(valid & ~(np.abs(norm - 1.0) <= quat_norm_tol),
                       lambda i: f"non-unit quaternion (|q| = {norm[i]:.6g})", where.state)
    control_label = where.control if control_times is not None else where.state
    _first_row_problem(~np.isfinite(u).all(axis=1), lambda j: "NaN/inf in the controls", control_label)
    big_u = np.abs(u) > MAX_ABS_VALUE
    _first_row_problem(big_u.any(axis=1), lambda j: f"control value {u[j][big_u[j]][0]:.6g} is out of range "
                       f"(|x| > {MAX_ABS_VALUE:g})", control_label)
    return t, r, q, v, w, u, t_c, valid, accel


# --------------------------------------------------------------------------- the pipeline


def _charge(reason_N, mask_N, reason: str) -> None:
    """Charge the rows of ``mask_N`` not yet charged to ``reason`` (the first reason that applies wins)."""
    reason_N[(reason_N == 0) & mask_N] = ROW_REASONS.index(reason) + 1


def _row_mask(t, r, v, w, t_c, valid, cfg, where, trim_uncovered, rep) -> tuple[np.ndarray, int, int]:
    """Which state rows are modelled, with every other row charged to a reason; also the used span [lo, hi)."""
    N = t.shape[0]
    rows = np.arange(N)
    reason_N = np.zeros(N, np.int8)
    lo, rep.start_note = start_index(t, r, v, w, valid, cfg)
    hi = N
    _charge(reason_N, rows < lo, "start")
    if lo < hi and t_c.shape[0] == 0 and not trim_uncovered:
        raise TrajectoryError(f"{where.control(0)}: no control rows")
    if lo < hi:
        lo, hi = cover_controls(t, t_c, lo, hi, cfg, where, trim_uncovered) if t_c.shape[0] else (hi, hi)
        _charge(reason_N, (rows < lo) | (rows >= hi), "uncovered")
    _charge(reason_N, ~valid, "invalid")
    return reason_N, lo, hi


def _select_rows(t, r, v, w, u, t_c, valid, cfg, where, trim_uncovered, rep) -> np.ndarray:
    """Each state row's reason to be dropped (0: modelled), with the row-level numbers of ``rep`` filled in."""
    reason_N, lo, hi = _row_mask(t, r, v, w, t_c, valid, cfg, where, trim_uncovered, rep)
    if u.shape[0]:
        _charge(reason_N, hold_controls(t, t_c, u)[1] > cfg.control_max_age_s, "stale_controls")
        rep.control_min, rep.control_max = u.min(0).tolist(), u.max(0).tolist()
    for k, reason in enumerate(ROW_REASONS, start=1):
        rep.dropped_s[reason] = float(np.sum(reason_N == k) / cfg.state_rate_hz)
    rep.gaps = int(np.sum(np.diff(t[lo:hi]) > cfg.gap_threshold_s)) if hi - lo > 1 else 0
    return reason_N


def _continuous_segments(t, r, q, v, w, accel, keep_N, cfg, rep) -> list[tuple]:
    """The regridded arrays of each continuous run of kept rows long enough to differentiate."""
    dt = 1.0 / cfg.state_rate_hz
    spans = segments(t, keep_N, cfg.gap_threshold_s)
    rep.segments = len(spans)
    rep.segment_s = [round((b - a) * dt, 3) for a, b in spans]
    rep.dropped_s["short_segment"] = sum(b - a for a, b in spans if b - a < MIN_DIFF_ROWS) * dt
    return [_segment(t, r, q, v, w, accel, a, b, dt) for a, b in spans if b - a >= MIN_DIFF_ROWS]


def _segment(t, r, q, v, w, accel, a: int, b: int, dt: float):
    """Regridded t, r, q (sign-continuous, unit), v, ω, accel of rows [a, b)."""
    q_c = continuous_quaternions(q[a:b])
    blocks = [r[a:b], q_c, v[a:b], w[a:b]] + ([] if accel is None else [accel[a:b]])
    tg, x = regrid(t[a:b], np.concatenate(blocks, axis=1), dt)
    q_c = x[:, 3:7] / np.linalg.norm(x[:, 3:7], axis=1, keepdims=True)
    return tg, x[:, :3], q_c, x[:, 7:10], x[:, 10:13], (x[:, 13:16] if accel is not None else None)


def _frames(rep: FlightReport, segs, dt, cfg: TrajectoryConfig, names) -> None:
    """Pool frame evidence over the flight's segments (weighted by length) and decide the frames."""
    evs, weights = [], []
    for tg, r, q, v, w, a in segs:
        if len(tg) >= MIN_EVIDENCE_ROWS:
            evs.append(frame_evidence(q, r, v, w, a, dt))
            weights.append(len(tg))
    if not evs:
        rep.velocity_frame = cfg.velocity_frame if cfg.velocity_frame != "auto" else "world"
        rep.rate_frame = cfg.rate_frame if cfg.rate_frame != "auto" else "body"
        return
    rep.evidence = {k: float(np.average([e[k] for e in evs], weights=weights)) for k in evs[0]}
    top = cfg.consistency_max_residual
    rep.velocity_frame, warn_v = choose_frame("v", cfg.velocity_frame, rep.evidence, cfg.frame_ratio, names, top)
    rep.rate_frame, warn_w = choose_frame("w", cfg.rate_frame, rep.evidence, cfg.frame_ratio, names, top)
    rep.warnings += [w for w in (warn_v, warn_w) if w]


def _window_mean(x_TK, m: int) -> np.ndarray:
    """Mean of ``x`` over each window of ``2m`` steps (trapezoid rule), ``[T − 2m, K]``: ∫ x dt / (2m dt)."""
    x = np.asarray(x_TK, np.float64)
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(0.5 * (x[1:] + x[:-1]), axis=0)])
    return (c[2 * m:] - c[:-2 * m]) / (2 * m)


def kinematics(segs, dt: float, baseline_s: float, baseline_w_s: float | None = None) -> consistency.Kinematics:
    """Both sides of Eq. 1's kinematic rows on the rows of ``segs`` long enough for the checks, concatenated.

    Each side is averaged over windows of ``baseline_s`` rather than differenced over one step: the
    increment of r (of q) over the window against the integral of v (of ω), so that the noise a
    position or attitude estimate carries is divided by the window's length instead of by 2 dt.
    ``baseline_w_s`` (default ``baseline_s``) is the window of q against ω.
    """
    m = max(1, int(round(0.5 * baseline_s / dt)))
    mw = max(1, int(round(0.5 * (baseline_s if baseline_w_s is None else baseline_w_s) / dt)))
    keep = [s for s in segs if len(s[0]) >= max(MIN_EVIDENCE_ROWS, 2 * m + 1, 2 * mw + 1)]
    cat = lambda blocks: np.concatenate(blocks, axis=0) if blocks else np.zeros((0, 3))  # noqa: E731
    r_dot, vw, vb, wq, wb, ww = [], [], [], [], [], []
    for _, r, q, v, w, _ in keep:
        r = np.asarray(r, np.float64)
        r_dot.append((r[2 * m:] - r[:-2 * m]) / (2 * m * dt))
        vw.append(_window_mean(v, m))
        vb.append(_window_mean(rotate_rows(q, v), m))
        step = bucketed(rotations.multiply, bucketed(rotations.conjugate, q[:-2 * mw]), q[2 * mw:])
        wq.append(bucketed(rotations.to_rotation_vector, step) / (2 * mw * dt))
        wb.append(_window_mean(w, mw))
        ww.append(_window_mean(rotate_rows_inverse(q, w), mw))
    return consistency.Kinematics(cat(r_dot), {"world": cat(vw), "body": cat(vb)}, cat(wq),
                                  {"body": cat(wb), "world": cat(ww)})


class InconsistentLogError(TrajectoryError):
    """A log whose quantities disagree with each other (a unit, a frame or the time column is mislabelled)."""


MAX_BASELINE_S = 0.5  # s, the longest window of the checks (a rotation within it must stay below π)


def _baselines(cfg: TrajectoryConfig, stream_steps: Mapping[str, float]) -> tuple[float, float]:
    """The windows of ṙ–v and q̇–ω: ``consistency_baseline_s``, or two steps of the slowest stream involved.

    A stream slower than the state clock is interpolated onto it; differenced within one of its own steps,
    the interpolation would read as disagreement (a 5 Hz position against a 100 Hz velocity).
    """
    def window(keys):
        slowest = max((stream_steps.get(k, 0.0) for k in keys), default=0.0)
        return min(max(cfg.consistency_baseline_s, 2.0 * slowest), max(MAX_BASELINE_S, cfg.consistency_baseline_s))

    return window("rv"), window("qw")


def _consistency(rep: FlightReport, segs, rebuild, cfg: TrajectoryConfig, names, origin: str, units,
                 alternatives, stream_steps: Mapping[str, float] = {}) -> None:  # noqa: B006 (read only)
    """Refuse a flight whose kinematics disagree (naming the cause and fix), unless ``accept_inconsistent``."""
    dt = 1.0 / cfg.state_rate_hz
    base_v, base_w = _baselines(cfg, stream_steps)
    kin = kinematics(segs, dt, base_v, base_w)
    if kin.r_dot.shape[0] == 0:
        return
    flag = {k: f"rerun with {_setting(names, key)}" for k, key in (("v", "velocity_frame"), ("w", "rate_frame"))}
    auto = tuple(k for k, f in (("v", cfg.velocity_frame), ("w", cfg.rate_frame)) if f == "auto")
    lim = consistency.Limits(cfg.consistency_max_residual, cfg.consistency_scale_tol, cfg.consistency_good_residual,
                             flag, auto)
    found = consistency.check(kin, rep.velocity_frame, rep.rate_frame, units, alternatives, lim,
                              lambda repl: kinematics(rebuild(repl), dt, base_v, base_w), rep.evidence)
    if not found:
        return
    if not cfg.accept_inconsistent:
        accept = _setting(names, "accept_inconsistent")
        raise InconsistentLogError(f"{origin}: {found[0].message}; if the log really disagrees with itself, pass "
                                   f"{accept}")
    rep.inconsistent = [p.message for p in found]
    rep.warnings += [f"accepted as inconsistent: {p.message}" for p in found]


def _cut(rep: FlightReport, seg, t0: float, t_c, u_c, cfg: TrajectoryConfig, rate_hz: float,
         part_s: float, min_part_s: float) -> list[dict]:
    """f̃ at the state rate (Eq. 1 inverse), resample, slice one segment into parts."""
    tg, r, q, v, w, _ = seg
    dt = 1.0 / cfg.state_rate_hz
    v_b, w_b = to_body(q, v, w, rep.velocity_frame, rep.rate_frame)
    f = bucketed(dynamics.observed_accelerations, q, v_b, w_b, dt=float(dt))
    u, _ = hold_controls(tg, t_c, u_c)
    arrays = {"t": tg - t0, "r": r, "q": q, "v": v_b, "w": w_b, "u": u, "f_obs": f}
    T = len(tg)
    one = Parts(rate_hz=cfg.state_rate_hz, **{k: a[None] for k, a in arrays.items()},
                length=np.array([T], np.int32), maneuver=np.zeros(1, np.int32), maneuver_names=(rep.maneuver,),
                source=(rep.name,), control_names=tuple(rep.control_names))
    out = pipeline.resample(one, rate_hz)
    n = int(out.length[0])
    rep.dropped_s["warmup"] += T * dt - n / rate_hz
    part_samples = int(round(part_s * rate_hz))
    slices = part_slices(n, part_samples, int(np.ceil(min_part_s * rate_hz - 1e-6)))
    kept = sum(b - a for a, b in slices)
    rep.dropped_s["remainder"] += (n - kept) / rate_hz
    rep.kept_s += kept / rate_hz
    rep.parts += len(slices)
    rep.short_parts += sum(1 for a, b in slices if b - a < part_samples)
    pieces = []
    for a, b in slices:
        p = {name: np.asarray(getattr(out, name)[0, a:b]) for name in ARRAY_FIELDS}
        p["source"], p["maneuver"] = f"{rep.name}/{p['t'][0]:.2f}", rep.maneuver
        pieces.append(p)
    return pieces


def from_trajectory(t, r, q, v, w, u, *, control_times=None, valid=None, accel=None,
                    control_names: Sequence[str] | None = None, rate_hz: float = PROTOCOL.rate_hz,
                    part_s: float = PROTOCOL.part_s,
                    min_part_s: float = MIN_PART_S, config: TrajectoryConfig = TrajectoryConfig(),
                    source: str = "trajectory", maneuver: str | None = None, where: RowNames | None = None,
                    trim_uncovered: bool = False,
                    names: Mapping[str, str] = {},  # noqa: B006 (read only)
                    origin: str | None = None, units: consistency.Units = {},  # noqa: B006
                    alternatives: consistency.Alternatives = {},  # noqa: B006
                    stream_steps: Mapping[str, float] = {}) -> tuple[Parts, FlightReport]:  # noqa: B006
    """Any logged flight -> parts at ``rate_hz`` with f̃ (Eq. 1 inverse) and body-frame v, ω.

    Args:
      t: ``[N]`` state times [s], strictly increasing, nominally at ``config.state_rate_hz``.
      r: ``[N, 3]`` position, world NED [m]; q: ``[N, 4]`` scalar-first, body -> world.
      v, w: ``[N, 3]`` velocity [m/s] and angular rate [rad/s] in the frames of
        ``config.velocity_frame`` / ``config.rate_frame`` (checked against the data).
      u: ``[M, C]`` controls at ``control_times`` ``[M]`` (their own clock; held,
        never interpolated), or ``[N, C]`` on the state clock when ``control_times`` is None.
      valid: ``[N]`` False where the log marks a row invalid (it splits the flight).
      accel: ``[N, 3]`` logged linear acceleration, used for the frame check only.
      control_names: one per column of u (default :func:`default_control_names`).
      rate_hz, part_s: output rate (an integer divisor of the state rate) and part length [s].
      min_part_s: a segment's tail of at least this [s] is kept as a shorter part (:data:`MIN_PART_S`).
      source, maneuver: the flight's name (parts are ``source/<start s>``) and its label.
      where: names rows in messages (e.g. ``file:line``); trim_uncovered: trim states
        the controls do not cover instead of failing.
      names: what the caller's users call each setting (CLI flags), for messages.
      origin: names the flight's file in messages (default ``source``).
      units, alternatives: how the front end labelled each quantity's unit and which other readings of it
        it can build, so that a failed consistency check names the likely cause (:mod:`consistency`).
      stream_steps: the median step [s] of each quantity ('r', 'q', 'v', 'w') on its own clock, when a front
        end resampled it onto the state clock (the checks' windows cover two of them).
    Returns:
      ``(parts, report)``; ``parts.t`` is time since ``t[0]``.
    """
    check_settings(rate_hz, part_s, min_part_s, config, names)
    where = where or RowNames.numbered(source)
    t, r, q, v, w, u, t_c, valid, accel = check_trajectory(t, r, q, v, w, u, control_times, valid, accel, where,
                                                          config.quat_norm_tol, source)
    names_c = tuple(control_names) if control_names is not None else default_control_names(u[None])
    if len(names_c) != u.shape[1]:
        raise HelijaxError(f"{source}: {len(names_c)} control names for {u.shape[1]} control columns")
    rep = FlightReport(name=source, maneuver=maneuver or source, rows=t.shape[0], control_rows=t_c.shape[0],
                       control_names=list(names_c), start_rule=config.start)
    if t.shape[0] == 0:
        rep.no_part_reason = "no rows"
        return _stack([], rate_hz, names_c), rep
    origin = origin or source
    clock = consistency.clock_problem(t, config.state_rate_hz, (config.min_log_rate_hz, config.max_log_rate_hz),
                                      "state", units)
    if clock:
        raise InconsistentLogError(f"{origin}: {clock}")
    reason_N = _select_rows(t, r, v, w, u, t_c, valid, config, where, trim_uncovered, rep)
    segs = _continuous_segments(t, r, q, v, w, accel, reason_N == 0, config, rep)
    _frames(rep, segs, 1.0 / config.state_rate_hz, config, names)

    def rebuild(replaced: dict):
        arr = {"r": r, "q": q, "v": v, "w": w, **{k: np.asarray(x, np.float64) for k, x in replaced.items()}}
        return _continuous_segments(t, arr["r"], arr["q"], arr["v"], arr["w"], None, reason_N == 0, config,
                                    FlightReport(name="", maneuver=""))

    _consistency(rep, segs, rebuild, config, names, origin, units, alternatives, stream_steps)
    pieces = [p for seg in segs for p in _cut(rep, seg, t[0], t_c, u, config, rate_hz, part_s, min_part_s)]
    if not pieces:
        why = "no valid row" if not np.any(reason_N == 0) else "no piece long enough for a part"
        rep.no_part_reason = f"{why} (dropped {rep.drops()})"
    return _stack(pieces, rate_hz, names_c), rep


# --------------------------------------------------------------------------- stacking


def _stack(pieces: list[dict], rate_hz: float, control_names: Sequence[str], meta: Mapping | None = None) -> Parts:
    """Parts from per-part arrays, padded with zeros to the longest (``length`` says what is real)."""
    names = tuple(sorted({p["maneuver"] for p in pieces}))
    C = len(control_names)
    lengths = [p["t"].shape[0] for p in pieces]
    T = max(lengths, default=0)
    arrays = {}
    for k in ARRAY_FIELDS:
        size = field_size(k, C)
        shape = (len(pieces), T) if size == 0 else (len(pieces), T, size)
        arrays[k] = np.zeros(shape, np.float64 if k == "t" else np.float32)
        for i, p in enumerate(pieces):
            arrays[k][i, : lengths[i]] = p[k]
    return Parts(rate_hz=rate_hz, **arrays, length=np.array(lengths, np.int32).reshape(-1),
                 maneuver=np.array([names.index(p["maneuver"]) for p in pieces], np.int32).reshape(-1),
                 maneuver_names=names, source=tuple(p["source"] for p in pieces), meta=dict(meta or {}),
                 control_names=tuple(control_names))


def stack_flights(flights: Sequence[Parts], rate_hz: float, meta: Mapping | None = None,
                  control_names: Sequence[str] | None = None) -> Parts:
    """Several flights' parts as one :class:`Parts` (maneuver names merged and sorted, zero-padded).

    Every flight must name the same controls; ``control_names`` is used when there is no flight.
    """
    control_sets = {f.control_names for f in flights}
    if len(control_sets) > 1:
        raise HelijaxError(f"flights name different controls: {sorted(control_sets)}")
    names_c = next(iter(control_sets)) if control_sets else tuple(control_names or ())
    pieces = []
    for f in flights:
        for p in range(f.num_parts):
            n = int(f.length[p])
            piece = {k: getattr(f, k)[p, :n] for k in ARRAY_FIELDS}
            piece["source"], piece["maneuver"] = f.source[p], f.maneuver_names[f.maneuver[p]]
            pieces.append(piece)
    return _stack(pieces, rate_hz, names_c, meta)


def join_flights(results: Sequence[tuple[Parts, FlightReport]], *, src: str, rate_hz: float, part_s: float,
                 min_part_s: float = MIN_PART_S, meta: Mapping | None = None,
                 control_names: Sequence[str] | None = None) -> tuple[Parts, ImportReport]:
    """Several flights' :func:`from_trajectory` results as one ``Parts`` and the :class:`ImportReport` of them.

    The report's ``to_dict`` goes into the parts' ``meta["import_report"]`` (it is saved with the dataset).
    """
    report = ImportReport(src=src, flights=[rep for _, rep in results], rate_hz=rate_hz, part_s=part_s,
                          min_part_s=min_part_s)
    meta = {**(meta or {}), "import_report": report.to_dict()}
    return stack_flights([p for p, _ in results], rate_hz, meta, control_names), report
