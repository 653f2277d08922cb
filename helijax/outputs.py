"""Where helijax writes: every output directory is staged, marked, and never replaces what helijax did not write.

The rule, for every command that writes (``simulate``, ``import-*``, ``fit``,
``evaluate --out``, ``reproduce``, the experiment scripts):

* an output is a directory of one *kind*, marked by its own metadata file
  (:data:`MARKERS`: ``dataset.json`` for a dataset, ``model.json`` for a fitted
  run, ``study.json`` for a report, ...);
* it is written into a fresh temporary sibling and renamed into place when
  complete, so a crash never leaves half an output under the real name;
* an existing directory of the same kind is replaced only with ``overwrite``;
  an empty directory is simply used; anything else (a regular file, a
  directory of another kind, a directory holding foreign files) is refused
  with one line naming the path, before any work is done.

Directories get the permissions of ``mkdir`` under the process umask (a plain
``mkdtemp`` would leave them 0700).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile

import numpy as np

from helijax.errors import HelijaxError

MARKERS = {
    "dataset": "dataset.json",  # helijax.data.dataset
    "run": "model.json",  # a fitted model (helijax fit, reproduce's runs/)
    "report": "study.json",  # a reproduce run
    "comparison": "comparison.json",  # helijax evaluate --out
    "sweep": "sweep.json",  # an experiment script's result
    "rollout": "rollout.json",  # helijax rollout --out
    "mpc": "mpc.json",  # helijax mpc --out
    "mpc-diagnosis": "diagnosis.json",  # experiments/mpc_diagnosis.py (make mpc-diagnosis)
    "logs": "logs.json",  # helijax simulate --format stanford: flight logs in the Stanford layout
    "bench": "bench.json",  # make bench (experiments/bench.py)
}
# A fitted run that was killed before it finished: its resumable checkpoints.
IN_PROGRESS_RUN = os.path.join("checkpoints", "run.json")


class OutputError(HelijaxError):
    """An output path that helijax refuses to write (it would lose a user's files)."""


def kind_of(path) -> str | None:
    """The helijax kind of the directory ``path`` (by its marker file), or None."""
    path = os.fspath(path)
    if not os.path.isdir(path):
        return None
    for kind, marker in MARKERS.items():
        if os.path.isfile(os.path.join(path, marker)):
            return kind
    if os.path.isfile(os.path.join(path, IN_PROGRESS_RUN)):
        return "run"
    return None


def _is_empty_dir(path: str) -> bool:
    return os.path.isdir(path) and not os.listdir(path)


def _writable_parent(path: str) -> str:
    """The nearest existing ancestor of ``path``; refuse if it is not a writable directory."""
    parent = os.path.dirname(os.path.abspath(path))
    probe = parent
    while not os.path.exists(probe):
        up = os.path.dirname(probe)
        if up == probe:
            break
        probe = up
    if not os.path.isdir(probe):
        raise OutputError(f"{path}: cannot be created ({probe} is not a directory)")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: cannot be written ({probe} is not writable)")
    return parent


def check_target(path, kind: str, *, overwrite: bool = False, flag: str = "--overwrite") -> str:
    """Refuse an output path before any work is done; returns ``"new"`` or ``"replace"``.

    ``"new"``: nothing (or an empty directory) is there. ``"replace"``: a
    helijax ``kind`` directory is there and ``overwrite`` was given.
    """
    if kind not in MARKERS:
        raise ValueError(f"unknown output kind {kind!r}")
    path = os.fspath(path)
    _writable_parent(path)
    if os.path.islink(path):  # even to an empty directory: the rename would replace the link, not fill its target
        raise OutputError(f"{path}: is a symbolic link ({os.readlink(path)}); give the directory itself")
    if not os.path.lexists(path) or _is_empty_dir(path):
        return "new"
    if not os.path.isdir(path) or os.path.islink(path):
        raise OutputError(f"{path}: exists and is not a directory; refusing to replace it")
    found = kind_of(path)
    if found != kind:
        what = ("helijax flight logs" if found == "logs" else f"a helijax {found}") if found else "not a helijax output"
        raise OutputError(f"{path}: exists and is {what} (no {MARKERS[kind]}); refusing to write a {kind} there")
    if not overwrite:
        raise OutputError(f"{path}: already holds a helijax {kind}; pass {flag} to replace it")
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: cannot be replaced (not writable)")
    return "replace"


def make_dir(path) -> None:
    """``os.makedirs`` with normal (umask) permissions, also for a ``mkdtemp`` directory."""
    os.makedirs(path, exist_ok=True)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o777 & ~umask)


@contextlib.contextmanager
def staged(path, kind: str, *, overwrite: bool = False, flag: str = "--overwrite"):
    """Yield a fresh temporary sibling of ``path``; rename it onto ``path`` when the block succeeds.

    The target is checked before the block runs (so a refusal costs no work)
    and again just before the rename. On an error the temporary directory is
    removed and ``path`` is left exactly as it was.
    """
    path = os.path.abspath(os.fspath(path))
    check_target(path, kind, overwrite=overwrite, flag=flag)
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(path)}.tmp-", dir=parent)
    make_dir(tmp)
    try:
        yield tmp
        commit(tmp, path, kind, overwrite=overwrite, flag=flag)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def commit(tmp: str, path: str, kind: str, *, overwrite: bool, flag: str = "--overwrite") -> None:
    """Rename the complete directory ``tmp`` onto ``path`` under the rule of :func:`check_target`."""
    action = check_target(path, kind, overwrite=overwrite, flag=flag)
    if action == "new":
        if os.path.isdir(path):
            os.rmdir(path)  # empty: nothing of the user's is lost
        os.replace(tmp, path)
        return
    # Move the old output aside before renaming the new one in: a crash at any point
    # leaves the old or the new directory under ``path``, never neither.
    trash = tempfile.mkdtemp(prefix=f".{os.path.basename(path)}.old-", dir=os.path.dirname(path))
    os.replace(path, os.path.join(trash, "old"))
    os.replace(tmp, path)
    shutil.rmtree(trash, ignore_errors=True)


def exclusive_sibling(path, suffix: str = ".tmp") -> str:
    """A new, empty, uniquely named file beside ``path`` (``O_EXCL`` via ``tempfile.mkstemp``): the one way
    helijax names a temporary file, so it can never reuse or clobber a file of the user's (``path + '.tmp'``)."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=suffix, dir=directory)
    os.close(fd)
    return tmp


@contextlib.contextmanager
def atomic_file(path):
    """Yield an :func:`exclusive_sibling` of ``path`` to write; rename it onto ``path`` when the block succeeds.

    On an error the temporary file is removed and ``path`` is untouched. The file gets normal (umask)
    permissions, not mkstemp's 0600.
    """
    path = os.fspath(path)
    tmp = exclusive_sibling(path)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def write_text_atomic(path, text: str) -> None:
    """Write a file through a temporary sibling and a rename (readers never see half of it)."""
    with atomic_file(path) as tmp, open(tmp, "w") as fh:
        fh.write(text)


def read_json_object(path, error=HelijaxError) -> dict:
    """The JSON object in ``path``; invalid JSON, an unreadable file or another JSON type is one ``error`` line."""
    try:
        with open(path, "rb") as fh:
            obj = json.loads(fh.read().decode("utf-8"))
    except json.JSONDecodeError as e:
        raise error(f"{path}:{e.lineno}: invalid JSON ({e.msg})") from None
    except (UnicodeDecodeError, OSError) as e:
        raise error(f"{path}: unreadable ({e})") from None
    if not isinstance(obj, dict):
        raise error(f"{path}: must hold a JSON object, not a {type(obj).__name__}")
    return obj


def jsonable(obj):
    """Tuples to lists, NumPy scalars and arrays to Python numbers and lists, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    return obj
