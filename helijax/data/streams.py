"""Logs whose quantities come on their own clocks -> one flight of the shared pipeline (paper Section V-A).

Autopilot logs (ArduPilot DataFlash, PX4 ULog) and many CSV exports record each
quantity as a *stream*: a message, a topic or a group of columns with its own
timestamps and rate. A front end (:mod:`helijax.data.csv_log`,
:mod:`helijax.data.dataflash`, :mod:`helijax.data.ulog`) parses its file into
:class:`Stream` s of r, q, v, ω and the controls, already in SI units and
helijax's frames, and :func:`flight_parts` then

1. checks every stream: finite values, increasing times, unit quaternions;
   each problem names the log's own line or message (``file:line: problem``),
   or, with ``skip``, drops the sample and lists it in the report;
2. builds the state clock: a uniform grid at ``state_rate_hz`` over the span
   every state stream covers, less the instants that fall inside a gap of any
   state stream (a step longer than ``stream_gap_factor`` times that stream's
   median step), so that a gap in any stream is a gap of the state clock and
   splits the flight instead of being interpolated across;
3. resamples each state stream onto the clock by linear interpolation between
   its two samples around each instant (q on the sign-continuous quaternion,
   then normalised);
4. hands the controls, on their own clock, to
   :func:`helijax.data.trajectory.from_trajectory`, which holds them onto the
   state clock (zero-order hold: never a control logged after t at t) and runs
   the rest of the pipeline (start rule, frame evidence, f̃, 50 Hz, parts).

Axis legend: n samples of a stream, k its columns, N instants of the state
clock, M control samples, C control channels.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import re
import sys
from typing import Callable, Mapping, Sequence

import numpy as np

from helijax import outputs
from helijax.data import consistency, flight_windows, pipeline, trajectory
from helijax.data.dataset import Parts, save_dataset
from helijax.data.trajectory import MAX_ABS_VALUE, FlightReport, ImportReport, RowNames, TrajectoryConfig
from helijax.errors import HelijaxError, not_a_file

# The command-line flag of each setting, so that messages name what the user typed.
FLAGS = {"rate_hz": "--rate", "part_s": "--part-seconds", "min_part_s": "--min-part-seconds", "start": "--start",
         "idle_skip_s": "--idle-seconds", "state_rate_hz": "--state-rate", "stream_gap_factor": "--gap-factor",
         "velocity_frame": "--frames auto to use", "rate_frame": "--frames auto to use",
         "accept_inconsistent": "--accept-inconsistent"}


# The flag that leaves bad samples out, as an error about one names it (the same words as a bad byte's).
SKIP_HINT = "--skip-bad-rows to leave it out; it is then listed in the report"


class LogFormatError(HelijaxError, ValueError):
    """A log that breaks its format or the pipeline's rules; the message names the file and the line or message."""


@dataclasses.dataclass(frozen=True)
class LogConfig(TrajectoryConfig):
    """Every threshold of a stream import, with units: the pipeline's (:class:`TrajectoryConfig`) and these.

    ``gap_threshold_s`` is not used as given: the state clock is a grid, so the
    pipeline splits wherever it misses an instant (1.5 steps; see
    :func:`flight_config`). ``control_max_age_s`` is raised to
    ``stream_gap_factor`` control steps for a control log slower than 1 / 0.1 s.
    """

    # A stream's step over this many times its median step is a gap (1.5: any lost sample, as the Stanford
    # importer's 0.015 s at 100 Hz); the state clock has no instant inside it.
    stream_gap_factor: float = 1.5
    maneuver_suffix: str = r"[_\-]?\d+$"  # regex stripped from a file name to give its maneuver label


DEFAULT_CONFIG = LogConfig()


@contextlib.contextmanager
def quiet():
    """Silence a parser's own prints, Python's and the C level's (file descriptors 1 and 2), while it runs.

    pymavlink's indexer prints a line for every stray byte, pyulog prints its
    warnings; the front ends check the same things themselves and report each
    once, as one line (an error, or a listed skip).
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "w") as null, contextlib.redirect_stdout(io.StringIO()), \
                contextlib.redirect_stderr(io.StringIO()):
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)


# --------------------------------------------------------------------------- streams


@dataclasses.dataclass(frozen=True)
class Stream:
    """One quantity of a log on its own clock: ``t [n]`` in s, ``x [n, k]`` in SI units and helijax's frames.

    ``where(i)`` names sample i, and the stream, in messages (``log.csv:17: velocity``,
    ``log.bin: ATT message 12``); ``valid[i]`` is False where the log itself marks the sample invalid.
    """

    name: str
    t: np.ndarray
    x: np.ndarray
    where: Callable[[int], str]
    valid: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    def select(self, keep_n) -> "Stream":
        """The samples where ``keep_n`` is True (``where`` still names them by their original index)."""
        idx = np.flatnonzero(keep_n)
        return dataclasses.replace(self, t=self.t[idx], x=self.x[idx],
                                   valid=None if self.valid is None else self.valid[idx],
                                   where=lambda i, w=self.where, idx=idx: w(int(idx[i])))


def _problems(s: Stream, quaternion: bool, tol: float) -> list[tuple[int, str]]:
    """``(sample, problem)`` of every bad sample: NaN/inf, out of range, non-unit q, time not increasing."""
    valid = np.ones(s.n, bool) if s.valid is None else s.valid
    bad = np.zeros(s.n, bool)
    out = []

    def mark(mask, text):
        for i in np.flatnonzero(mask & ~bad):
            out.append((int(i), text(int(i))))
        bad[:] |= mask

    mark(~np.isfinite(s.t), lambda i: "time is NaN/inf")
    finite = np.isfinite(s.x).all(axis=1)
    mark(valid & ~finite, lambda i: f"NaN/inf in the values {np.round(s.x[i], 6).tolist()}")
    big = np.abs(np.where(np.isfinite(s.x), s.x, 0.0)) > MAX_ABS_VALUE
    mark(valid & big.any(axis=1), lambda i: f"value {s.x[i][big[i]][0]:.6g} is out of range "
         f"(|x| > {MAX_ABS_VALUE:g}: no logged quantity is this large; float32 arithmetic overflows)")
    if quaternion:
        norm = np.linalg.norm(s.x, axis=1)
        mark(valid & ~(np.abs(norm - 1.0) <= tol), lambda i: f"non-unit quaternion (|q| = {norm[i]:.6g})")
    # a sample is out of order if its time is not after every earlier good sample's time
    t_good = np.where(bad, -np.inf, s.t)
    prev_max = np.concatenate([[-np.inf], np.maximum.accumulate(t_good)[:-1]])
    mark(~bad & (s.t <= prev_max), lambda i: ("duplicate" if s.t[i] == prev_max[i] else "decreasing")
         + f" timestamp {s.t[i]:.6f} s (an earlier sample has {prev_max[i]:.6f} s)")
    return sorted(out)


def checked(s: Stream, *, quaternion: bool = False, tol: float = 0.01, skip: bool = False,
            file: str = "") -> tuple[Stream, list]:
    """``s`` without bad samples, and ``[file, where, problem]`` of each; without ``skip`` the first is an error."""
    found = _problems(s, quaternion, tol)
    if found and not skip:
        i, problem = found[0]
        raise LogFormatError(f"{s.where(i)}: {problem} (pass {SKIP_HINT})")
    keep = np.ones(s.n, bool)
    keep[[i for i, _ in found]] = False
    skipped = [[file, s.where(i).removeprefix(f"{file}:").strip(), p] for i, p in found]
    out = s.select(keep) if found else s
    if out.n < 2:
        raise LogFormatError(f"{s.where(0) if s.n else file}: {s.name}: {out.n} usable sample"
                             f"{'s' if out.n != 1 else ''}, a stream needs at least 2")
    return out, skipped


def median_step(t_n) -> float:
    """The nominal sampling step of a stream [s] (median: robust to jitter and a few gaps)."""
    return float(np.median(np.diff(t_n)))


def stream_summary(s: Stream, gap_factor: float) -> dict:
    """What the report says about one stream: samples, rate, and its gaps on its own clock."""
    steps = np.diff(s.t)
    limit = gap_factor * median_step(s.t)
    gaps = steps > limit
    out = {"samples": s.n, "rate_hz": round(1.0 / median_step(s.t), 3), "gaps": int(gaps.sum()),
           "gap_s": round(float(steps[gaps].sum()), 3)}
    if s.valid is not None:
        out["invalid"] = int(np.sum(~s.valid))
    return out


# --------------------------------------------------------------------------- the state clock


def in_gap(t_N, s: Stream, gap_factor: float) -> np.ndarray:
    """``[N]`` True where an instant lies strictly inside a gap of ``s`` (a step over ``gap_factor`` median steps)."""
    steps = np.diff(s.t)
    long_ = np.append(steps > gap_factor * median_step(s.t), False)
    i = np.clip(np.searchsorted(s.t, t_N + trajectory.CLOCK_TOL_S, side="right") - 1, 0, s.n - 1)
    return long_[i] & (t_N - s.t[i] > trajectory.CLOCK_TOL_S)


def state_clock(states: Sequence[Stream], dt: float, gap_factor: float, file: str) -> np.ndarray:
    """``t0 + k dt`` over the span every state stream covers, without the instants inside any stream's gap."""
    t0 = max(s.t[0] for s in states)
    t1 = min(s.t[-1] for s in states)
    if t1 < t0:
        spans = ", ".join(f"{s.name} {s.t[0]:.3f}-{s.t[-1]:.3f} s" for s in states)
        raise LogFormatError(f"{file}: the state streams do not overlap in time ({spans})")
    t_N = t0 + np.arange(int(np.floor((t1 - t0) / dt + 1e-6)) + 1) * dt
    keep = np.ones(t_N.shape[0], bool)
    for s in states:
        keep &= ~in_gap(t_N, s, gap_factor)
    return t_N[keep]


def resample(s: Stream, t_N, quaternion: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``s`` at the instants ``t_N`` (linear between the samples around each; q normalised) and their validity.

    An instant is valid when the samples it is interpolated from are valid.
    """
    x = pipeline.continuous_sign(s.x[None])[0] if quaternion else s.x
    out = np.stack([np.interp(t_N, s.t, x[:, k]) for k in range(x.shape[1])], axis=1)
    if quaternion:
        out /= np.linalg.norm(out, axis=1, keepdims=True)
    if s.valid is None:
        return out, np.ones(t_N.shape[0], bool)
    i = np.clip(np.searchsorted(s.t, t_N + trajectory.CLOCK_TOL_S, side="right") - 1, 0, s.n - 1)
    on_sample = np.abs(t_N - s.t[i]) <= trajectory.CLOCK_TOL_S
    nxt = np.where(on_sample, i, np.minimum(i + 1, s.n - 1))
    return out, s.valid[i] & s.valid[nxt]


# --------------------------------------------------------------------------- one flight


@dataclasses.dataclass(frozen=True)
class LogFlight:
    """One flight as a front end read it: state streams (r NED, q scalar-first body -> NED, v, ω) and controls.

    ``velocity_frame``/``rate_frame`` ('world' NED or 'body' FRD) are checked
    against the data by the pipeline. ``mapping`` says which log field gave
    each quantity (it is reported); ``skipped`` lists ``[file, where, problem]``
    of what the parser already dropped (with ``skip``).
    """

    file: str
    name: str
    maneuver: str
    r: Stream
    q: Stream
    v: Stream
    w: Stream
    u: Stream
    control_names: tuple[str, ...]
    velocity_frame: str = "world"
    rate_frame: str = "body"
    mapping: Mapping[str, str] = dataclasses.field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    skipped: tuple = ()
    # How the log labels each quantity's unit (section -> (unit, {unit: SI value})) and other readings the front
    # end can build (section -> {reading: (state key, thunk -> Stream, what the log says instead, frame)}), for the
    # consistency check.
    units: Mapping = dataclasses.field(default_factory=dict)
    alternatives: Mapping = dataclasses.field(default_factory=dict)
    # [k, 2] s: the windows the vehicle flew in (armed and airborne, from the log's events); the state clock has no
    # instant outside them. None: the log does not say, and all of it is used.
    windows: np.ndarray | None = None
    # What the log itself says about why its quantities may disagree (ArduPilot: the EKF was only a passenger);
    # it is part of the refusal when the consistency check fails.
    inconsistent_note: str = ""


def _with_note(message: str, note: str) -> str:
    """A consistency refusal with the front end's note put before its advice (``; if the log really ...``)."""
    if not note:
        return message
    head, sep, advice = message.partition("; if the log really disagrees")
    return f"{head}; {note}{sep}{advice}"


def shortest_part(part_s: float, min_part_s: float) -> str:
    """The shortest part an import writes, named by its flag (``3 s (--min-part-seconds)``)."""
    if min_part_s < part_s:
        return f"{min_part_s:g} s ({FLAGS['min_part_s']})"
    return f"{part_s:g} s ({FLAGS['part_s']})"


def _check_span(t_N, dt: float, part_s: float, min_part_s: float, fl: "LogFlight") -> None:
    """State data covering less than the shortest part hold no flight: say so before any check (a fragment)."""
    covered = t_N.shape[0] * dt  # the state clock's instants, gaps and time outside the windows left out
    if covered < min(part_s, min_part_s):
        spans = ", ".join(f"{k} {getattr(fl, k).name} {getattr(fl, k).t[0]:.2f}-{getattr(fl, k).t[-1]:.2f} s"
                          for k in "rqvw")
        raise LogFormatError(f"{fl.file}: the state data cover only {covered:.2f} s ({spans}), less than the "
                             f"shortest part, {shortest_part(part_s, min_part_s)}: the log holds no flight long "
                             "enough")


def flight_config(config: LogConfig, control_t_M=None) -> LogConfig:
    """The pipeline settings of one flight: splits at any missing instant, controls held up to 1.5 of their steps."""
    cfg = dataclasses.replace(config, gap_threshold_s=1.5 / config.state_rate_hz)
    if control_t_M is not None and len(control_t_M) > 1:
        age = config.stream_gap_factor * median_step(control_t_M)
        cfg = dataclasses.replace(cfg, control_max_age_s=max(config.control_max_age_s, age))
    return cfg


def _finite_above(value, low: float) -> bool:
    try:
        x = float(value)
    except (TypeError, ValueError):
        return False
    return bool(np.isfinite(x) and x > low)


def check_settings(rate_hz: float, part_s: float, min_part_s: float, config: LogConfig) -> None:
    """Every setting in its domain, else one line naming its flag (exit 2), before any work."""
    if not _finite_above(config.stream_gap_factor, 1.0):
        raise HelijaxError(f"--gap-factor must be a finite number > 1, got {config.stream_gap_factor!r}")
    if not _finite_above(config.state_rate_hz, 0.0):
        raise HelijaxError(f"--state-rate must be a finite number of Hz > 0, got {config.state_rate_hz!r}")
    trajectory.check_settings(rate_hz, part_s, min_part_s, flight_config(config), FLAGS)


def _frames(cfg: LogConfig, fl: LogFlight) -> LogConfig:
    """The frames the log states, unless the config says ``auto`` (follow the evidence, flight by flight)."""
    return dataclasses.replace(cfg, velocity_frame="auto" if cfg.velocity_frame == "auto" else fl.velocity_frame,
                               rate_frame="auto" if cfg.rate_frame == "auto" else fl.rate_frame)


def flight_parts(fl: LogFlight, *, rate_hz: float, part_s: float, min_part_s: float, config: LogConfig,
                 skip: bool = False) -> tuple[Parts, FlightReport]:
    """One flight's streams -> parts and its report (steps 1-4 of the module docstring)."""
    tol = config.quat_norm_tol
    found = {k: checked(getattr(fl, k), quaternion=(k == "q"), tol=tol, skip=skip, file=fl.file) for k in "rqvwu"}
    streams = {k: s for k, (s, _) in found.items()}
    skipped = list(fl.skipped) + [x for _, sk in found.values() for x in sk]
    valid_u = np.ones(streams["u"].n, bool) if streams["u"].valid is None else streams["u"].valid
    u = streams["u"].select(valid_u)  # controls the log marks invalid are not held (their states go stale)
    cfg = flight_config(config, u.t)
    gap = config.stream_gap_factor
    for k in "rqvwu":
        clock = consistency.clock_problem(streams[k].t, cfg.state_rate_hz, (cfg.min_log_rate_hz,
                                          cfg.max_log_rate_hz), streams[k].name, fl.units)
        if clock:
            raise LogFormatError(f"{fl.file}: {clock}")
    t_N = state_clock([streams[k] for k in "rqvw"], 1.0 / cfg.state_rate_hz, gap, fl.file)
    if fl.windows is not None:
        t_N = t_N[flight_windows.inside(t_N, fl.windows)]
        if t_N.shape[0] < 2:
            raise LogFormatError(f"{fl.file}: the state streams hold no data inside the flight's windows "
                                 f"({fl.mapping.get('flight', '')})")
    _check_span(t_N, 1.0 / cfg.state_rate_hz, part_s, min_part_s, fl)
    arrays, valid_N = {}, np.ones(t_N.shape[0], bool)
    for k in "rqvw":
        arrays[k], ok = resample(streams[k], t_N, quaternion=(k == "q"))
        valid_N &= ok
    where = RowNames(lambda i: f"{fl.file}: state clock t = {t_N[i]:.3f} s", u.where)
    try:
        parts, rep = trajectory.from_trajectory(
            t_N, arrays["r"], arrays["q"], arrays["v"], arrays["w"], u.x, control_times=u.t, valid=valid_N,
            control_names=fl.control_names, rate_hz=rate_hz, part_s=part_s, min_part_s=min_part_s,
            config=_frames(cfg, fl),
            source=fl.name, maneuver=fl.maneuver, where=where, trim_uncovered=True, names=FLAGS, origin=fl.file,
            units=fl.units, alternatives=_on_clock(fl.alternatives, t_N),
            stream_steps={k: median_step(streams[k].t) for k in "rqvw"})
    except trajectory.InconsistentLogError as e:
        raise LogFormatError(_with_note(str(e), fl.inconsistent_note)) from None
    except trajectory.TrajectoryError as e:
        raise LogFormatError(str(e)) from None
    rep.skipped = skipped
    rep.inputs = {f"{k} ({streams[k].name})": stream_summary(streams[k], gap) for k in "rqvwu"}
    if u.n < streams["u"].n:
        rep.inputs[f"u ({u.name})"]["marked_invalid"] = streams["u"].n - u.n
    rep.mapping = dict(fl.mapping)
    rep.mapping["controls held"] = f"up to {cfg.control_max_age_s:g} s after each {u.name} sample"
    rep.warnings = list(fl.warnings) + rep.warnings
    return parts, rep


# --------------------------------------------------------------------------- files and datasets


def _on_clock(alternatives: Mapping, t_N) -> dict:
    """A front end's other readings of a quantity (thunks of streams) as thunks of rows on the state clock."""
    return {section: {name: (key, lambda key=key, make=make: resample(make(), t_N, quaternion=key == "q")[0], label,
                             frame) for name, (key, make, label, frame) in options.items()}
            for section, options in alternatives.items()}


def find_logs(src, suffixes: Sequence[str], what: str) -> list[str]:
    """``src`` itself, or the files under the directory ``src`` ending in one of ``suffixes`` (any case), sorted."""
    src = os.fspath(src)
    if os.path.isfile(src):
        return [src]
    if not os.path.isdir(src):
        raise LogFormatError(f"{src}: {not_a_file(src, 'no such file or directory')}")
    found = sorted(os.path.join(src, f) for f in os.listdir(src)
                   if f.lower().endswith(tuple(s.lower() for s in suffixes)) and os.path.isfile(os.path.join(src, f)))
    if not found:
        raise LogFormatError(f"{src}: no {what} ({' or '.join(suffixes)} files) in this directory")
    return found


def flight_name(path: str) -> str:
    """A flight's name: its file name without the suffix (parts are ``<name>/<start s>``)."""
    return os.path.splitext(os.path.basename(path))[0]


def maneuver_of(path: str, config: LogConfig) -> str:
    """Maneuver label: the file name without a trailing number (flip_loop3.csv -> flip_loop), else the name."""
    name = flight_name(path)
    return re.sub(config.maneuver_suffix, "", name) or name


def import_logs(paths: Sequence[str], read: Callable[[str], LogFlight], *, src: str, generator: str,
                rate_hz: float, part_s: float, min_part_s: float, config: LogConfig, skip: bool,
                meta: Mapping | None = None, progress=None) -> tuple[Parts, ImportReport]:
    """Read each log (``read(path) -> LogFlight``), run it through :func:`flight_parts`, join the flights."""
    done = []
    for path in (progress(paths) if progress else paths):
        fl = read(path)
        done.append(flight_parts(fl, rate_hz=rate_hz, part_s=part_s, min_part_s=min_part_s, config=config, skip=skip))
    names = {tuple(p.control_names) for p, _ in done}
    if len(names) > 1:
        raise LogFormatError(f"{src}: the logs name different controls {sorted(names)}; import them separately")
    full = {"generator": generator, "config": dataclasses.asdict(config), "state_rate_hz": config.state_rate_hz,
            "anti_alias_delay_s": pipeline.anti_alias_delay_s(config.state_rate_hz, rate_hz), **(meta or {})}
    return trajectory.join_flights(done, src=src, rate_hz=rate_hz, part_s=part_s, min_part_s=min_part_s,
                                   meta=full, control_names=next(iter(names)) if names else None)


def _segments(report: ImportReport) -> str:
    """Why no segment gave a part: the longest, and each flight's, in seconds (empty when none was left)."""
    lengths = {f.name: f.segment_s for f in report.flights if f.segment_s}
    if not lengths:
        return ""
    each = "; ".join(f"{name} {', '.join(f'{s:.2f}' for s in sorted(seg, reverse=True)[:5])}"
                     f"{' ...' if len(seg) > 5 else ''}" for name, seg in list(lengths.items())[:3])
    longest = max(s for seg in lengths.values() for s in seg)
    return (f": no continuous segment after the start is long enough, the longest is {longest:.2f} s "
            f"(segments [s]: {each}{'; ...' if len(lengths) > 3 else ''})")


def write_dataset(parts: Parts, report: ImportReport, src: str, out, overwrite: bool) -> None:
    """Write an import's parts atomically; an import without a part is an error (nothing is written)."""
    if parts.num_parts == 0:
        drops = ", ".join(f"{k.replace('_', ' ')} {report.dropped(k):.1f} s"
                          for k in trajectory.DROP_REASONS if report.dropped(k) > 0)
        short = f", or shorter of >= {report.min_part_s:g} s" if report.min_part_s < report.part_s else ""
        raise LogFormatError(f"{src}: no part survived the import (parts of {report.part_s:g} s{short}; "
                             f"{len(report.flights)} flights; dropped {drops or 'nothing'}; "
                             f"{len(report.skipped)} skipped rows or samples){_segments(report)}")
    save_dataset(parts, out, overwrite=overwrite)


def read_head(path: str, size: int) -> bytes:
    """The first ``size`` bytes of a log file; a missing or empty file is one line naming it."""
    problem = not_a_file(path)
    if problem:
        raise LogFormatError(f"{path}: {problem}")
    with open(path, "rb") as fh:
        head = fh.read(size)
    if not head:
        raise LogFormatError(f"{path}: empty file")
    return head


def check_out(out, overwrite: bool) -> None:
    """Refuse ``--out`` before any work (:func:`helijax.outputs.check_target`, the rule of every command)."""
    outputs.check_target(out, "dataset", overwrite=overwrite)


def import_to_dataset(importer: Callable, src, out, *, overwrite: bool = False, **kwargs) -> tuple[Parts, ImportReport]:
    """``importer(src, **kwargs)`` (a front end's ``import_*``), then write ``out`` atomically.

    ``out`` is checked first (:func:`helijax.outputs.check_target`): an existing
    dataset is replaced only with ``overwrite``, anything else is refused, before
    any work. On any error nothing is written.
    """
    check_out(out, overwrite)
    parts, report = importer(src, **kwargs)
    write_dataset(parts, report, os.fspath(src), out, overwrite)
    return parts, report
