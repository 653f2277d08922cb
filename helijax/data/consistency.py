"""Do a log's quantities agree with each other? The kinematic rows of Eq. 1 as a check of units and frames.

Whatever the vehicle, ṙ = C12 v (the first row of Eq. 1) and q̇ = ½ q ⊗ [0, ω]
(the second) hold for a correctly labelled log. A log whose velocity is in
another frame, whose attitude is in degrees labelled radians, or whose position
is in metres labelled feet breaks them, and f̃ computed from it is wrong by up
to hundreds of m/s². :func:`check` measures, on the rows a flight keeps
(concatenated over its continuous segments):

* ``v``: ṙ against v in the frame used (world, or body rotated by C12);
* ``w``: the body rates implied by q̇ against ω in the frame used;
* the best-fit scale of each (ṙ ≈ k v, ω_q ≈ k ω): a factor away from 1 with a good
  scaled fit is a unit error when there is evidence for one: the factor is near a known unit
  ratio (0.3048 ft/m, 57.3 deg/rad, 2π rad/rev, 1000 ms/s, 1e6 µs/s, 3.6 km/h ...), or it cuts
  the residual to half or less. Another factor is the noise of a log with small rates.

A residual above :attr:`TrajectoryConfig.consistency_max_residual` (or a scale
off by more than ``consistency_scale_tol``) is a :class:`Problem`: the quantity,
the likely cause and the fix, with the residual the fix would give. When the
front end labels its units (``units``) the cause names the unit; when it can
build the quantity another way (``alternatives``: another unit of an Euler
attitude, another quaternion order or world frame), each is tried and the best
is named. Residuals are relative, ``median ‖a − b‖ / max(median ‖b‖, floor)``:
medians so a few outliers (a seam, a smoother spike) cannot outvote the flight,
a floor so a hovering log's sensor noise is not mistaken for disagreement; and
both sides are window means over ``consistency_baseline_s`` (the increment of r
or q against the integral of v or ω: :func:`helijax.data.trajectory.kinematics`),
so a noisy position or attitude estimate is not differenced over one step.

Axis legend: T rows kept (all segments), N rows of the state clock.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Mapping

import numpy as np

# A speed and a body rate this small are at sensor-noise level: residuals are relative to at least these.
SPEED_FLOOR_MPS = 0.5  # m/s
RATE_FLOOR_RADPS = 0.2  # rad/s (11 °/s)
# Known unit ratios a best-fit factor is matched against when the front end names no unit family.
KNOWN_FACTORS = {"ft vs m": 0.3048, "deg vs rad": math.pi / 180, "rad vs rev": 1 / (2 * math.pi),
                 "a factor 1000 (ms vs s, mm vs m)": 1e-3, "a factor 1e6 (µs vs s)": 1e-6, "cm vs m": 0.01,
                 "km/h vs m/s": 1 / 3.6, "kn vs m/s": 1852 / 3600, "mph vs m/s": 0.44704}
# Without a known ratio, a factor is evidence of a unit error only if it cuts the residual to this share or less:
# a consistent log with small rates fits best at some factor off 1 (0.81 in PX4's simulator) that barely helps.
UNIT_CUT = 0.5

# units: section -> (labelled unit, {unit: SI value of one unit}) as the front end read it.
Units = Mapping[str, tuple[str, Mapping[str, float]]]


@dataclasses.dataclass(frozen=True)
class Problem:
    """One failed check: the section it names (``velocity``, ``attitude`` ...) and the one-line message."""

    section: str
    message: str


def residual(a_TK, b_TK, floor: float) -> float:
    """``median ‖a − b‖ / max(median ‖b‖, floor)`` over rows: 0 is a perfect fit, about 1 or more no fit."""
    num = np.median(np.linalg.norm(a_TK - b_TK, axis=-1))
    return float(num / max(float(np.median(np.linalg.norm(b_TK, axis=-1))), floor, 1e-12))


def best_scale(a_TK, b_TK) -> float:
    """Least-squares ``k`` in ``b ≈ k a`` (1 when a is all zero)."""
    den = float(np.sum(a_TK * a_TK))
    return float(np.sum(a_TK * b_TK) / den) if den > 0 else 1.0


@dataclasses.dataclass(frozen=True)
class Kinematics:
    """Both sides of each kinematic row on the kept rows: ṙ against v (world axes), ω from q̇ against ω (body)."""

    r_dot: np.ndarray  # [T, 3]
    v_world: dict  # frame hypothesis ('world', 'body') -> [T, 3] the logged v in world coordinates
    w_q: np.ndarray  # [T, 3]
    w_body: dict  # frame hypothesis ('body', 'world') -> [T, 3] the logged ω in body coordinates

    def v_fit(self, frame: str) -> float:
        return residual(self.v_world[frame], self.r_dot, SPEED_FLOOR_MPS)

    def w_fit(self, frame: str) -> float:
        return residual(self.w_body[frame], self.w_q, RATE_FLOOR_RADPS)


# section -> {another reading: (state key 'r'|'q'|'v'|'w', thunk -> [N, k] rows, what the log says instead,
#             the frame of v or ω under that reading, 'world' | 'body', or None: the frames used)}
Alternatives = Mapping[str, Mapping[str, tuple[str, Callable[[], np.ndarray], str, str | None]]]


@dataclasses.dataclass(frozen=True)
class Limits:
    """The thresholds of :func:`check` (from ``TrajectoryConfig``) and how the caller's users name the fixes."""

    max_residual: float  # a residual above this fails the check
    scale_tol: float
    good_residual: float  # an explanation (another frame, unit or reading) must fit at least this well
    frame_fix: Mapping[str, str]  # 'v' / 'w' -> how to set that frame (a flag or a map key)
    auto: tuple = ()  # kinds ('v', 'w') whose frame the evidence chose: it must fit to ``good_residual``


def _matching_units(k: float, labelled: str, family: Mapping[str, float], tol: float, up: bool) -> list[str]:
    """Units of ``family`` whose SI value is ``labelled``'s times ``k`` (``up``) or divided by ``k``."""
    target = family[labelled] * k if up else family[labelled] / k
    return [u for u, s in family.items() if u != labelled and abs(math.log(s / target)) <= math.log1p(tol)]


def _known_factor(k: float, tol: float) -> str:
    """The name of the known unit ratio ``k`` (or its inverse) is within ``tol`` of, else ''."""
    for name, f in KNOWN_FACTORS.items():
        if any(abs(math.log(k / x)) <= math.log1p(tol) for x in (f, 1.0 / f)):
            return name
    return ""


def _factor_name(k: float, tol: float) -> str:
    name = _known_factor(k, tol)
    return f" ({name})" if name else ""


def _labelled_ratio(k: float, sides, units: Units, tol: float) -> bool:
    """``k`` turns a labelled unit of either side into another unit of its family (``big ≈ k small``)."""
    return any(section in units and _matching_units(k, units[section][0], units[section][1], tol, up)
               for section, up in zip(sides, (False, True), strict=True))


def _off_scale(k: float, res: float, scaled: float, sides, units: Units, lim: Limits) -> bool:
    """A best-fit factor away from 1 that fits well and is evidence of a unit error, even at a small residual.

    Evidence is a factor near a known unit ratio (or one that turns a labelled unit into another of its
    family), or a large cut in the residual (to ``UNIT_CUT`` of it or less); any other factor is noise.
    """
    # a residual of 0: half the rows or more agree exactly (an estimate at rest), and the factor is the others' alone
    if res == 0 or not (k > 0 and abs(math.log(k)) > math.log1p(lim.scale_tol) and scaled <= lim.max_residual):
        return False
    return bool(_known_factor(k, lim.scale_tol) or _labelled_ratio(k, sides, units, lim.scale_tol)
                or scaled <= UNIT_CUT * res)


def _unit_problem(k: float, big: str, small: str, units: Units, lim: Limits, what: str, res: float,
                  scaled: float) -> Problem:
    """``big ≈ k small`` at a good scaled fit: name the labelled unit ``k`` turns into a known one."""
    causes = []
    for section, up in ((big, False), (small, True)):  # (a wrong time unit fails the clock check first)
        if section in units:
            labelled, family = units[section]
            causes += [(section, f"[{section}] looks like {u} labelled {labelled}", family[u], family[labelled])
                       for u in _matching_units(k, labelled, family, lim.scale_tol, up)]
    if causes:
        head = " or ".join(c[1] for c in causes[:3])
        section = causes[0][0]
    else:
        head, section = f"[{big}]/[{small}] disagree by a factor {k:.4g}{_factor_name(k, lim.scale_tol)}", small
        head += ": a unit error"
    return Problem(section, f"{head} ({what}: residual {res:.3g}; with the factor it would be {scaled:.3g})")


def _alternatives(sections, alternatives: Alternatives, rebuild, fit) -> tuple[str, float] | None:
    """The best other readings of ``sections`` (``rebuild`` replaces state arrays), named, and their fit.

    Readings that fit about as well as the best (within 2x) are all named: the kinematics cannot tell them apart.
    """
    tried = []
    for section in sections:
        for option, (key, thunk, labelled, frame) in alternatives.get(section, {}).items():
            tried.append((fit(rebuild({key: thunk()}), frame), f"[{section}] looks like {option} labelled {labelled}"))
    if not tried:
        return None
    best = min(v for v, _ in tried)
    return " or ".join(t for v, t in tried if v <= 2 * best + 1e-9), best  # the failing quantity's first


def check(kin: Kinematics, velocity_frame: str, rate_frame: str, units: Units, alternatives: Alternatives,
          lim: Limits, rebuild: Callable[[dict], Kinematics], evidence: dict) -> list[Problem]:
    """Every failed kinematic check of a flight (empty: the log agrees with itself); fills ``evidence``."""
    problems = []
    v_fit = lambda kn, f: kn.v_fit(f or velocity_frame)  # noqa: E731
    w_fit = lambda kn, f: kn.w_fit(f or rate_frame)  # noqa: E731
    for kind, frame, other, sides, sections in (
            ("v", velocity_frame, "body" if velocity_frame == "world" else "world", ("position", "velocity"),
             ("velocity", "position")),
            ("w", rate_frame, "world" if rate_frame == "body" else "body", ("attitude", "rates"),
             ("attitude", "rates"))):
        a = kin.v_world[frame] if kind == "v" else kin.w_body[frame]
        b = kin.r_dot if kind == "v" else kin.w_q
        floor = SPEED_FLOOR_MPS if kind == "v" else RATE_FLOOR_RADPS
        res, k = residual(a, b, floor), best_scale(a, b)
        scaled = residual(k * a, b, floor)
        evidence[f"{kind}_residual"], evidence[f"{kind}_scale"] = res, k
        what = "ṙ against v" if kind == "v" else "q̇ against ω"
        top = lim.good_residual if kind in lim.auto else lim.max_residual
        off_scale = _off_scale(k, res, scaled, sides, units, lim)
        if res <= top and not off_scale:
            continue
        name = "velocity" if kind == "v" else "rates"
        res_other = kin.v_fit(other) if kind == "v" else kin.w_fit(other)
        # every explanation the data allow, the best-fitting one named (an explanation must itself fit well)
        found = [(res_other, Problem(name, f"[{name}] looks like {other}-frame {kind} labelled {frame} ({what}: "
                                     f"residual {res:.3g}; in {other} axes it would be {res_other:.3g}); "
                                     f"{lim.frame_fix[kind]} {other}"))]
        if off_scale:
            found.append((scaled, _unit_problem(k, *sides, units, lim, what, res, scaled)))
        alt = _alternatives(sections, alternatives, rebuild, v_fit if kind == "v" else w_fit)
        if alt is not None:
            text, value = alt
            section = text[1:text.index("]")]
            found.append((value, Problem(section, f"{text} ({what}: residual {res:.3g}; read so it would be "
                                         f"{value:.3g})")))
        value, best = min(found, key=lambda x: x[0])
        if value <= lim.good_residual:
            problems.append(best)
        else:
            problems.append(Problem(name, f"[{sides[0]}]/[{sides[1]}] {what} fit neither in {frame} "
                                    f"(residual {res:.3g}) nor in {other} axes ({res_other:.3g}), at any one "
                                    f"scale{_offset(a, b) if kind == 'v' else ''}: check the frames "
                                    "(NED/ENU/body), the units" + (" and the quaternion order" if kind == "w" else "")
                                    + f" of [{sides[0]}] and [{sides[1]}]"))
    return problems


def _offset(v_TK, r_dot_TK) -> str:
    """The median of ṙ − v along each world axis: a steady offset is a position drifting against its velocity
    (an estimator's position pulled by GPS while its velocity is not), which no unit or frame explains."""
    m = np.median(r_dot_TK - v_TK, axis=0)
    return f" (ṙ − v has medians {', '.join(f'{x:.2g}' for x in m)} m/s along N, E, D)"


def clock_problem(t_n, state_rate_hz: float, span_limits_hz: tuple[float, float], name: str,
                  units: Units) -> str:
    """'' if a stream's sampling rate is plausible for a flight log, else what the time column looks like."""
    if len(t_n) < 2:
        return ""
    step = float(np.median(np.diff(t_n)))
    rate = 1.0 / step if step > 0 else math.inf
    lo, hi = span_limits_hz
    if lo <= rate <= hi:
        return ""
    span = float(t_n[-1] - t_n[0])
    head = (f"[time] the {name} samples are {_duration(step)} apart ({rate:.4g} Hz) and the log spans only "
            f"{_duration(span)}" if rate > hi else
            f"[time] the {name} samples are {_duration(step)} apart ({rate:.4g} Hz), slower than any flight log "
            f"(the log spans {_duration(span)})")
    if "time" in units:
        labelled, family = units["time"]
        # the unit that puts the rate nearest the state clock
        best = min(family, key=lambda u: abs(math.log(rate * family[labelled] / family[u] / state_rate_hz)))
        if best != labelled:
            f = family[best] / family[labelled]
            head += (f": looks like {best} labelled {labelled} (with {best} it would span {_duration(span * f)} "
                     f"at {rate / f:.4g} Hz)")
    else:
        head += f": expected {lo:g}-{hi:g} Hz (is the time column in another unit?)"
    return head


def _duration(seconds: float) -> str:
    for unit, s in (("s", 1.0), ("ms", 1e-3), ("µs", 1e-6), ("ns", 1e-9)):
        if abs(seconds) >= s:
            return f"{seconds / s:.3g} {unit}"
    return f"{seconds:.3g} s"
