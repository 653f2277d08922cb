"""Shared test helpers (imported by test modules; pytest puts this directory on sys.path)."""

import hashlib
import os
import subprocess

import numpy as np
from scipy import signal

from helijax.data import pipeline


def tree_digest(root) -> dict:
    """Path -> sha256 of every file below ``root`` (or of ``root`` itself if it is a file)."""
    root = str(root)
    if os.path.isfile(root):
        return {root: hashlib.sha256(open(root, "rb").read()).hexdigest()}
    out = {}
    for dp, _, fn in os.walk(root):
        for f in fn:
            p = os.path.join(dp, f)
            out[os.path.relpath(p, root)] = hashlib.sha256(open(p, "rb").read()).hexdigest()
    return out


def lock_folder(path, locked: bool) -> None:
    """Make a folder unwritable (root ignores modes: the immutable flag, chattr) or writable again."""
    if os.geteuid() == 0:
        subprocess.run(["chattr", "+i" if locked else "-i", str(path)], check=True, capture_output=True)
    else:
        os.chmod(path, 0o555 if locked else 0o755)


def filtered_true_f_errors(parts, report, toy, idle_s: float, toy_rate_hz: float = 100.0) -> np.ndarray:
    """f̃ of imported toy flights minus the toy's true f through the same causal anti-alias filter: ``[M, 6]``.

    Parts name their flight ``<name>_<k>`` (toy part k, logged after ``idle_s`` of idle); the
    output sample at t is the filter output at raw time t + delay. Samples within the filter's
    length of a segment's first sample (where the filter is one-sided) are left out.
    """
    taps = pipeline.anti_alias_taps(round(toy_rate_hz / parts.rate_hz))
    delay = parts.meta["anti_alias_delay_s"]
    filtered = signal.lfilter(taps, 1.0, np.asarray(toy.f_true, np.float64), axis=1)
    errs = []
    for p in range(parts.num_parts):
        k = int(parts.source[p].split("/")[0].rsplit("_", 1)[1])
        idx = np.round((parts.t[p] + delay - idle_s) * toy_rate_hz).astype(int)
        seg_start = int(round((report.flights[k].dropped_s["start"] - idle_s) * toy_rate_hz))
        ok = idx - seg_start >= len(taps) + 1
        errs.append((parts.f_obs[p] - filtered[k, idx])[ok])
    return np.concatenate(errs)
