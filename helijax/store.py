"""The stage store: each study stage's result on disk under a key that names everything it was computed from.

A stage (a fit, an ablation, the rollouts, the MPC table) is a pure function of
its config subtree, the study seed, its inputs and the data, so its result can be
kept and read back instead of computed again. The key is

    sha256(canonical JSON of {stage, version, config, seed, inputs, data, code})

with ``config`` the stage's config subtree, ``inputs`` the keys of the stages it
reads, ``data`` the dataset's SHA-256 (:func:`helijax.runs.data_hash`) and
``code`` :func:`code_id`, a hash of helijax's own source files (``__version__``
never changes, so it cannot tell two helijax apart). Change any of them and the
key changes; change nothing and a second run finds every entry.

Layout, beside the data cache (``ROOT/store`` for the cache ``ROOT/data``)::

    STORE/<key>/entry.json    the marker: stage, version, the key's recipe, created; its mtime is 'last used'
    STORE/<key>/value.json    the result (helijax.stage_results: JSON, arrays in .npz beside it)
    STORE/.work/<key>/        a training stage's checkpoints while it runs (a killed run resumes from them)

Like the data cache (:mod:`helijax.sim.cache`), an entry is written into a
temporary sibling and renamed into place whole, so a crash leaves no entry and
two runs at once are safe: the second writer of a key finds the name taken and
drops its copy (both computed the same value). ``gc`` removes only directories
marked by a helijax ``entry.json``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import functools
import hashlib
import json
import os
import shutil
import tempfile
import time

from helijax import outputs
from helijax.errors import HelijaxError

MARKER = "entry.json"
WORK = ".work"  # STORE/.work/<key>/: a training stage's checkpoints until its entry is written
STORE_FORMAT = 1
_TMP_PREFIX = ".tmp-"
_PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__))


ENV = "HELIJAX_STORE"  # names the store root, overriding the default beside the data cache


def default_root(cache_root: str) -> str:
    """``$HELIJAX_STORE`` if set, else beside the data cache: ``<parent of cache_root>/store`` (``./store`` for the
    default cache ``./data``)."""
    return os.environ.get(ENV) or os.path.join(os.path.dirname(os.path.abspath(cache_root)), "store")


def canonical_json(obj) -> str:
    """One text per value: dataclasses as dicts, tuples as lists, keys sorted, no whitespace, no NaN."""
    return json.dumps(_plain(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def _plain(obj):
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _plain(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return outputs.jsonable(obj)


@functools.lru_cache(maxsize=None)
def code_id(package_dir: str = _PACKAGE_DIR) -> str:
    """SHA-256 over the sorted relative paths and bytes of every ``.py`` file of the helijax package."""
    h = hashlib.sha256()
    paths = []
    for root, dirs, files in os.walk(package_dir):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        paths += [os.path.join(root, f) for f in files if f.endswith(".py")]
    for path in sorted(paths, key=lambda p: os.path.relpath(p, package_dir)):
        rel = os.path.relpath(path, package_dir).replace(os.sep, "/")
        with open(path, "rb") as fh:
            body = fh.read()
        h.update(f"{rel}\0{len(body)}\0".encode())
        h.update(body)
    return h.hexdigest()


def stage_key(stage: str, version: int, config, seed: int, inputs: dict[str, str], data: str | None,
              code: str | None = None) -> str:
    """The key of one stage result: the hash of everything it is computed from (module docstring)."""
    return hashlib.sha256(canonical_json(key_recipe(stage, version, config, seed, inputs, data, code)).encode()
                          ).hexdigest()


def key_recipe(stage: str, version: int, config, seed: int, inputs: dict[str, str], data: str | None,
               code: str | None = None) -> dict:
    """What :func:`stage_key` hashes, as a dict (kept in each entry's marker, so an entry says what it is)."""
    return {"stage": stage, "version": int(version), "config": _plain(config), "seed": int(seed),
            "inputs": dict(sorted(inputs.items())), "data": data, "code": code_id() if code is None else code}


class StoreError(HelijaxError):
    """A store directory helijax refuses to use."""


@dataclasses.dataclass(frozen=True)
class Entry:
    """One stored result as ``helijax store ls`` shows it."""

    key: str
    stage: str
    path: str
    size: int  # bytes on disk
    created: float  # s since the epoch
    last_used: float  # s since the epoch (the marker's mtime)


class Store:
    """Stage results under ``root``, one directory per key, each written whole or not at all."""

    def __init__(self, root: str):
        self.root = os.path.abspath(os.fspath(root))
        if os.path.exists(self.root) and not os.path.isdir(self.root):
            raise StoreError(f"{self.root}: exists and is not a directory; cannot hold the stage store")

    def path(self, key: str) -> str:
        return os.path.join(self.root, key)

    def has(self, key: str) -> bool:
        return _read_marker(self.path(key)) is not None

    def open(self, key: str) -> str | None:
        """The entry directory of ``key`` if it is complete (its use is recorded as the marker's mtime), else None."""
        path = self.path(key)
        if _read_marker(path) is None:
            return None
        try:
            os.utime(os.path.join(path, MARKER))
        except OSError:  # a read-only store still serves its entries
            pass
        return path

    def marker(self, key: str) -> dict:
        """The marker of ``key``'s entry ({} when there is none)."""
        return _read_marker(self.path(key)) or {}

    def put(self, key: str, recipe: dict, write, computed_s: float | None = None) -> str:
        """Write an entry: ``write(tmp_dir)`` fills a temporary sibling, then it is renamed onto ``STORE/key``.

        An exception in ``write`` leaves no entry. If another run wrote ``key`` first, its entry is kept and
        this copy dropped (a key names one value). Returns the entry's directory.
        """
        os.makedirs(self.root, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=f"{_TMP_PREFIX}{key[:16]}-", dir=self.root)
        outputs.make_dir(tmp)
        try:
            write(tmp)
            marker = {"helijax_store": STORE_FORMAT, "key": key, "stage": recipe.get("stage"),
                      "created": time.time(), "computed_s": computed_s, "recipe": recipe}
            with open(os.path.join(tmp, MARKER), "w") as fh:  # last: a directory with it is complete
                json.dump(outputs.jsonable(marker), fh, indent=1)
            try:
                os.rename(tmp, self.path(key))
            except OSError:
                if not self.has(key):
                    raise
                shutil.rmtree(tmp, ignore_errors=True)  # another run's entry of the same key won
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return self.path(key)

    @contextlib.contextmanager
    def work_dir(self, key: str):
        """Yield the fixed working directory of ``key``'s computation (``STORE/.work/<key>``), locked.

        A training stage keeps its checkpoints there, so a killed run resumes from them. While another run
        holds the lock (the same stage computed twice at once), this one works in a private temporary
        directory instead and resumes nothing. :meth:`finish_work` removes the directory once the entry exists.
        """
        base = os.path.join(self.root, WORK)
        os.makedirs(base, exist_ok=True)
        lock = open(os.path.join(base, f"{key}.lock"), "a")
        try:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                with tempfile.TemporaryDirectory(prefix=f"{_TMP_PREFIX}{key[:16]}-", dir=base) as tmp:
                    yield tmp
                return
            path = os.path.join(base, key)
            os.makedirs(path, exist_ok=True)
            yield path
        finally:
            lock.close()  # closing the file releases the lock

    def finish_work(self, key: str, path: str) -> None:
        """Remove ``key``'s working directory ``path`` (its entry is written: nothing is left to resume); a private
        one of :meth:`work_dir` is left to its context (it is another run's fixed directory that is locked)."""
        if os.path.abspath(path) != os.path.join(self.root, WORK, key):
            return
        shutil.rmtree(path, ignore_errors=True)
        with contextlib.suppress(OSError):
            os.remove(os.path.join(self.root, WORK, f"{key}.lock"))

    def entries(self) -> list[Entry]:
        """Every complete helijax entry, oldest use first."""
        if not os.path.isdir(self.root):
            return []
        out = []
        for name in os.listdir(self.root):
            path = os.path.join(self.root, name)
            marker = _read_marker(path)
            if marker is None:
                continue
            out.append(Entry(key=name, stage=str(marker.get("stage")), path=path, size=_size(path),
                             created=float(marker.get("created", 0.0)),
                             last_used=os.path.getmtime(os.path.join(path, MARKER))))
        return sorted(out, key=lambda e: e.last_used)

    def gc(self, older_than_days: float | None = None, everything: bool = False, now: float | None = None) -> list[str]:
        """Remove helijax entries unused for ``older_than_days`` (or all of them with ``everything``), working
        directories of killed stages as old (:meth:`work_dir`, unless a run holds them), and the temporary
        directories of writers dead for a day; returns the removed paths. Foreign files stay."""
        if not everything and older_than_days is None:
            raise StoreError("store gc: say what to remove (--older-than DAYS or --all)")
        if older_than_days is not None and not older_than_days >= 0:
            raise StoreError(f"store gc: --older-than must be a number of days ≥ 0 (got {older_than_days})")
        now = time.time() if now is None else now
        removed = []
        for entry in self.entries():
            if everything or now - entry.last_used > older_than_days * 86400.0:
                shutil.rmtree(entry.path)
                removed.append(entry.path)
        work = os.path.join(self.root, WORK)
        for name in sorted(os.listdir(work)) if os.path.isdir(work) else []:
            path = os.path.join(work, name)
            if os.path.isdir(path) and not name.startswith(_TMP_PREFIX) and (
                    everything or now - os.path.getmtime(path) > older_than_days * 86400.0):
                with open(os.path.join(work, f"{name}.lock"), "a") as lock:
                    try:
                        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    except BlockingIOError:
                        continue  # a run is computing it now
                    shutil.rmtree(path, ignore_errors=True)
                    os.remove(os.path.join(work, f"{name}.lock"))
                removed.append(path)
        if os.path.isdir(self.root):
            for name in os.listdir(self.root):
                path = os.path.join(self.root, name)
                if name.startswith(_TMP_PREFIX) and os.path.isdir(path) and now - os.path.getmtime(path) > 86400.0:
                    shutil.rmtree(path, ignore_errors=True)
                    removed.append(path)
        return removed


def _read_marker(path: str) -> dict | None:
    """The marker of a complete helijax entry at ``path`` (its key must be the directory's name), else None."""
    try:
        with open(os.path.join(path, MARKER), "rb") as fh:
            marker = json.loads(fh.read().decode("utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(marker, dict) or marker.get("helijax_store") != STORE_FORMAT:
        return None
    return marker if marker.get("key") == os.path.basename(path) else None


def _size(path: str) -> int:
    total = 0
    for root, _, files in os.walk(path):
        total += sum(os.path.getsize(os.path.join(root, f)) for f in files)
    return total
