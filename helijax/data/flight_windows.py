"""When a vehicle was armed and airborne, from the events its log records: the windows an import keeps.

Autopilots log changes of state, not the state: ArduPilot writes an ``EV``
event when the vehicle is armed or disarmed and when its land detector says it
has left the ground or landed. A window opens at an "on" event and closes at
the next "off" event (or at the end of the log); the time an import keeps is
the intersection of the armed and the airborne windows. Times in s; a window
list is ``[k, 2]`` (start, end), sorted and disjoint.
"""

from __future__ import annotations

import numpy as np


def windows(t_n, on_n, off_n, end: float, start_on: bool = False, start: float = -np.inf) -> np.ndarray:
    """``[k, 2]`` windows of a state switched on by events ``on_n`` and off by ``off_n`` (both ``[n]`` bool).

    An "on" event while on and an "off" event while off change nothing (ArduCopter 3.3 logs ARMED again
    without a DISARMED between). ``start_on``: the state holds from ``start`` until the first event.
    """
    out, opened = [], start if start_on else None
    for t, on, off in zip(np.asarray(t_n, np.float64), on_n, off_n, strict=True):
        if on and opened is None:
            opened = float(t)
        elif off and opened is not None:
            out.append((opened, float(t)))
            opened = None
    if opened is not None:
        out.append((opened, float(end)))
    return np.array([w for w in out if w[1] > w[0]], np.float64).reshape(-1, 2)


def intersect(a_k2, b_k2) -> np.ndarray:
    """The windows inside both ``a`` and ``b``."""
    out = [(max(a0, b0), min(a1, b1)) for a0, a1 in a_k2 for b0, b1 in b_k2 if min(a1, b1) > max(a0, b0)]
    return np.array(sorted(out), np.float64).reshape(-1, 2)


def total(w_k2) -> float:
    """The time the windows cover [s]."""
    return float(np.sum(w_k2[:, 1] - w_k2[:, 0])) if len(w_k2) else 0.0


def inside(t_n, w_k2) -> np.ndarray:
    """``[n]`` True where ``t`` lies in a window (start and end included)."""
    t = np.asarray(t_n, np.float64)
    keep = np.zeros(t.shape, bool)
    for w0, w1 in w_k2:
        keep |= (t >= w0) & (t <= w1)
    return keep


def describe(w_k2, most: int = 5) -> str:
    """The windows' lengths, longest first (``12.3, 4.0 s``, ``12.3 s and 4 shorter``)."""
    lengths = sorted((float(b - a) for a, b in w_k2), reverse=True)
    more = f" and {len(lengths) - most} shorter" if len(lengths) > most else ""
    return ", ".join(f"{x:.1f}" for x in lengths[:most]) + " s" + more
