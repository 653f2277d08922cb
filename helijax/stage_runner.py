"""Runs the study's stages through the store: a stage whose key is stored is read, any other is computed and kept.

Also the progress lines on stdout and the record of each stage (reused or run,
its wall time) that the report lists. Steps that are not stored (loading the
data, the protocol, scoring, figures) are timed the same way.
"""

from __future__ import annotations

import dataclasses
import os
import time

from helijax import store as store_
from helijax.stage_results import load_value, save_value

REUSED, RAN, RESUMED, NOT_STORED = "reused", "ran", "resumed", "not stored"


@dataclasses.dataclass(frozen=True)
class StageRecord:
    """One stage of a run as the report lists it."""

    name: str  # fixed stage name (the same in every run, so two runs' tables line up)
    label: str  # what it does, in words (may name config values)
    status: str  # REUSED | RAN | RESUMED (ran on from a killed run's checkpoints) | NOT_STORED
    seconds: float  # wall time of this run's step (reading the entry, when reused)
    key: str | None = None  # the store key (None: not stored)
    computed_s: float | None = None  # wall time of the computation that made the entry


class Runner:
    """Stage after stage of one study run, against one store."""

    def __init__(self, store: store_.Store, seed: int, total: int, version: int, verbose: bool = True):
        self.store, self.seed, self.total, self.version, self.verbose = store, seed, total, version, verbose
        self.records: list[StageRecord] = []
        self.data: str | None = None  # the data's SHA-256, once the data stage has run
        self.common: dict[str, str] = {}  # input keys every stage reads (the prepared data)

    def _say(self, text: str) -> None:
        if self.verbose:
            print(f"[{len(self.records) + 1}/{self.total}] {text}", flush=True)

    def step(self, name: str, fn, *args, label: str | None = None, **kwargs):
        """Run ``fn(*args, **kwargs)``, not stored, timed."""
        label = label or name
        self._say(f"{label} ...")
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        self._record(StageRecord(name, label, NOT_STORED, time.perf_counter() - t0))
        return out

    def key(self, name: str, config, inputs: dict[str, str] | None = None) -> str:
        """The store key of stage ``name`` with its config subtree and input keys (:func:`helijax.store.stage_key`)."""
        return store_.stage_key(name, self.version, config, self.seed, {**self.common, **(inputs or {})},
                                self.data)

    def stage(self, name: str, config, compute, *, inputs: dict[str, str] | None = None, label: str | None = None,
              work: bool = False):
        """Stage ``name``: its stored result if its key is in the store, else ``compute()`` kept there.

        ``work``: ``compute(work_dir)`` gets the stage's fixed working directory (:meth:`Store.work_dir`) for
        its checkpoints, so a stage killed before its entry was written resumes there. ``-> (value, key)``; the
        value is always the one read back from the entry, so a run that computed a stage and a later run that
        reused it continue from the same numbers.
        """
        label = label or name
        inputs = {**self.common, **(inputs or {})}
        recipe = store_.key_recipe(name, self.version, config, self.seed, inputs, self.data)
        key = store_.stage_key(name, self.version, config, self.seed, inputs, self.data)
        t0 = time.perf_counter()
        path = self.store.open(key)
        if path is not None:
            value = load_value(path)
            seconds = time.perf_counter() - t0
            computed = self.store.marker(key).get("computed_s")
            self._say(f"{label}: reused ({seconds:.1f} s; computed in "
                      f"{'?' if computed is None else f'{computed:.1f}'} s)")
            self._record(StageRecord(name, label, REUSED, seconds, key, computed), quiet=True)
            return value, key
        self._say(f"{label} ...")
        status = RAN
        if work:
            with self.store.work_dir(key) as work_dir:
                status = RESUMED if os.listdir(work_dir) else RAN
                value = compute(work_dir)
                computed = time.perf_counter() - t0
                path = self.store.put(key, recipe, lambda tmp: save_value(tmp, value), computed_s=computed)
                self.store.finish_work(key, work_dir)
        else:
            value = compute()
            computed = time.perf_counter() - t0
            path = self.store.put(key, recipe, lambda tmp: save_value(tmp, value), computed_s=computed)
        value = load_value(path)
        self._record(StageRecord(name, label, status, time.perf_counter() - t0, key, computed))
        return value, key

    def _record(self, record: StageRecord, quiet: bool = False) -> None:
        self.records.append(record)
        if not quiet:
            n = len(self.records)
            if self.verbose:
                print(f"[{n}/{self.total}] {record.label}: {record.seconds:.1f} s", flush=True)

    def summary(self) -> list[dict]:
        """Every stage of the run, in order: name, label, reused / ran / not stored, seconds, key."""
        return [dataclasses.asdict(r) for r in self.records]
