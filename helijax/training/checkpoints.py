"""Orbax checkpoints of one training run: state, best-on-validation and history, saved together.

A run's checkpoint directory holds ``run.json`` (what the run *is*: the model,
a fingerprint of its prepared data, the split seed, rate, horizon and the full
training config) and one orbax step directory per checkpoint with two items,
``state`` (arrays) and ``history`` (JSON), committed atomically by orbax, so a
kill between them can never lose half the history.

* A resume whose identity differs from ``run.json`` is refused, naming the
  field (another seed would contaminate the test split; other data or another
  horizon would mix runs).
* If the newest checkpoint is unreadable (truncated or zeroed files), the
  newest intact one is used, with a warning saying which.
* A folder that cannot be written is found before orbax starts a save, and is
  one error naming the last intact step.

helijax says each of these in its own one line; orbax's and tensorstore's
messages about them (absl logs, a failed save's never-awaited coroutine, a failed
restore's reads ending on a closed event loop) are kept off stderr.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import sys
import tempfile
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from helijax import outputs
from helijax.errors import HelijaxError

RUN_JSON = "run.json"


@contextlib.contextmanager
def _quiet_orbax():
    """Orbax's own logs and warnings off for one call: helijax reports what they are about in one line.

    Its absl logs (an ERROR for each corrupt step read, a WARNING for each missing
    metadata file); and, after a save that failed, the RuntimeWarning of the
    coroutine it built for that save and never awaited, raised from its worker
    thread while :meth:`Checkpoints.save` waits for it (``catch_warnings``
    changes the process's filters, so that thread's warning is filtered too).
    """
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"coroutine '_async_serialize\w*' was never awaited",
                                    category=RuntimeWarning)
            yield
    finally:
        logger.setLevel(level)


class _AbandonedReads:
    """``sys.unraisablehook`` while a :class:`Checkpoints` may restore: drops tensorstore's late reads.

    When orbax's restore of a corrupt step fails, it closes its event loop with
    reads still in flight; each that ends later tries to post to the closed loop
    and is reported as an unraisable ``RuntimeError: Event loop is closed`` from
    tensorstore's threads, at any time until the run ends. Exactly that error is
    dropped; every other one goes on to the hook that was there before.
    """

    def __init__(self):
        self.previous = sys.unraisablehook
        self.active = True
        sys.unraisablehook = self

    def __call__(self, unraisable):
        if not (self.active and _read_on_closed_loop(unraisable)):
            self.previous(unraisable)

    def remove(self) -> None:
        self.active = False
        if sys.unraisablehook is self:
            sys.unraisablehook = self.previous


def _read_on_closed_loop(unraisable) -> bool:
    """True for the unraisable ``RuntimeError('Event loop is closed')`` of asyncio's ``call_soon_threadsafe``."""
    tb = unraisable.exc_traceback
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return (unraisable.object is None and unraisable.exc_type is RuntimeError
            and str(unraisable.exc_value) == "Event loop is closed" and tb is not None
            and tb.tb_frame.f_code.co_name == "_check_closed"
            and os.path.basename(tb.tb_frame.f_code.co_filename) == "base_events.py")


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def identity_difference(old: dict, new: dict) -> list[str]:
    """Dotted names of the fields where two run identities differ."""
    a, b = _flatten(old), _flatten(new)
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


class Checkpoints:
    """The checkpoints of one run in ``directory`` (created), bound to its ``identity``."""

    def __init__(self, directory, identity: dict, *, max_to_keep: int, resume: bool):
        import orbax.checkpoint as ocp

        self.directory = os.path.abspath(os.fspath(directory))
        outputs.make_dir(self.directory)
        self.identity = json.loads(json.dumps(identity))  # as it will read back
        self._ocp = ocp
        self._late_reads = None  # the hook that drops a failed restore's late reads, until close()
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        with _quiet_orbax():
            self.manager = ocp.CheckpointManager(self.directory, options=options)
            latest = self.manager.latest_step()
        run_json = os.path.join(self.directory, RUN_JSON)
        if latest is not None and not resume:
            raise HelijaxError(f"{self.directory} already holds a checkpoint (step {latest}); pass --resume to "
                               "continue it, or --overwrite to start the run again")
        if latest is not None:
            self._check_identity(run_json)
        outputs.write_text_atomic(run_json, json.dumps(self.identity, indent=1))

    def _check_identity(self, run_json: str) -> None:
        try:
            with open(run_json) as fh:
                old = json.load(fh)
        except (OSError, json.JSONDecodeError) as e:
            raise HelijaxError(f"{run_json}: unreadable ({e}); cannot tell which run these checkpoints belong "
                               "to, so they cannot be resumed") from None
        diff = identity_difference(old, self.identity)
        if old.get("model") != self.identity.get("model"):
            raise HelijaxError(f"{self.directory}: this run is {old.get('model')}, not {self.identity.get('model')}; "
                               "refusing to resume it as another model")
        if diff:
            shown = ", ".join(f"{k} ({_get(old, k)!r} -> {_get(self.identity, k)!r})" for k in diff[:4])
            raise HelijaxError(f"{self.directory} holds a different run; refusing to resume it: differs in "
                               f"{shown}{' ...' if len(diff) > 4 else ''}")

    def latest_step(self) -> int | None:
        with _quiet_orbax():
            return self.manager.latest_step()

    def save(self, step: int, tree, history: list) -> None:
        """Save the array pytree ``tree`` and the JSON ``history`` as checkpoint ``step``, atomically."""
        ocp = self._ocp
        args = ocp.args.Composite(state=ocp.args.StandardSave(tree), history=ocp.args.JsonSave(history))
        try:
            # Checked first, so orbax never starts a save it cannot finish (it would leave a coroutine un-awaited)
            probe = tempfile.mkdtemp(prefix=".writable-", dir=self.directory)
            os.rmdir(probe)
            with _quiet_orbax():
                self.manager.save(int(step), args=args, force=True)
                self.manager.wait_until_finished()
        except Exception as e:  # noqa: BLE001 -- orbax wraps the OSError; anything else is re-raised
            cause = _os_error(e)
            if cause is None:
                raise
            with _quiet_orbax():
                intact = [s for s in self.manager.all_steps() if s != int(step)]
            kept = f"the last intact checkpoint, step {max(intact)}, is kept" if intact else "no checkpoint was kept"
            raise HelijaxError(f"{self.directory}: cannot write checkpoint step {step} ({type(cause).__name__}: "
                               f"{cause.strerror or cause}); {kept}; make the folder writable and rerun with "
                               "--resume") from None

    def restore(self, like) -> tuple[int, object, list]:
        """``(step, tree, history)`` of the newest readable checkpoint; ``like`` gives shapes and dtypes."""
        ocp = self._ocp
        abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), jnp.asarray(a).dtype), like)
        tried, unreadable = [], []
        if self._late_reads is None:
            self._late_reads = _AbandonedReads()
        with _quiet_orbax():
            steps = sorted(self.manager.all_steps(), reverse=True)
        for step in steps:
            empty = _empty_store_file(os.path.join(self.directory, str(step)))
            if empty:  # tensorstore would fail on it from its own threads, printing tracebacks of a closed loop
                tried.append(f"step {step} (empty {os.path.relpath(empty, self.directory)})")
                unreadable.append(step)
                continue
            try:
                with _quiet_orbax():  # a corrupt step is reported in one line below
                    got = self.manager.restore(step, args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(abstract), history=ocp.args.JsonRestore()))
                tree, history = got["state"], got["history"]
                if not isinstance(history, list):
                    raise ValueError("history is not a list")
            except Exception as e:  # noqa: BLE001 — any unreadable checkpoint falls back to an older one
                tried.append(f"step {step} ({type(e).__name__}: {str(e).splitlines()[0][:100] if str(e) else ''})")
                unreadable.append(step)
                continue
            if tried:
                warnings.warn(f"{self.directory}: newest checkpoint unreadable ({'; '.join(tried)}); "
                              f"resuming from step {step} and removing the unreadable ones", stacklevel=2)
                self._remove(unreadable)
            return int(step), tree, history
        raise HelijaxError(f"{self.directory}: no readable checkpoint to resume from"
                           + (f" ({'; '.join(tried)})" if tried else ""))

    def _remove(self, steps) -> None:
        """Delete unreadable checkpoints (helijax's own) so the resumed run can write those steps again."""
        with _quiet_orbax():
            for step in steps:
                try:
                    self.manager.delete(step)
                except Exception:  # noqa: BLE001 — orbax may not parse a corrupt step; its directory is ours
                    shutil.rmtree(os.path.join(self.directory, str(step)), ignore_errors=True)
            self.manager.reload()

    def wait(self) -> None:
        with _quiet_orbax():
            self.manager.wait_until_finished()

    def close(self) -> None:
        """Finish pending saves, release orbax's background workers and put back the unraisable hook."""
        try:
            with _quiet_orbax():
                self.manager.close()
        finally:
            if self._late_reads is not None:
                self._late_reads.remove()
                self._late_reads = None


def _os_error(e: BaseException) -> OSError | None:
    """The OSError behind ``e`` (itself, or in its chain of causes), or None."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, OSError):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def _empty_store_file(step_dir: str) -> str:
    """The first empty ``manifest.ocdbt`` or data file of a checkpoint step ('' if none): a truncated write.

    Orbax's own empty markers (``commit_success.txt``, ``_CHECKPOINT_METADATA`` ...) are not store files.
    """
    for dirpath, _, files in os.walk(step_dir):
        for name in files:
            path = os.path.join(dirpath, name)
            if (name == "manifest.ocdbt" or os.path.basename(dirpath) == "d") and os.path.getsize(path) == 0:
                return path
    return ""


def _get(d: dict, dotted: str):
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return None
        d = d[part]
    return d
