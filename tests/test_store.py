"""The stage store: keys that change with exactly what a stage is computed from, entries written whole or not at
all, results that come back bit for bit, and ls / gc that touch only helijax's entries."""

import dataclasses
import json
import os
import time

import numpy as np
import pytest

from helijax import store, training
from helijax.cli import main
from helijax.configs import MpcSolver
from helijax.data import pipeline
from helijax.stage_results import Fitted, load_value, save_value


class Killed(BaseException):
    """A kill mid-write (a BaseException, like KeyboardInterrupt: no ``except Exception`` catches it)."""


BASE = dict(stage="relu-net", version=1, config={"recipe": {"hidden_units": 16, "steps": 100}}, seed=0,
            inputs={"prepared": "a" * 64}, data="d" * 64, code="c" * 64)


def key(**change):
    return store.stage_key(**{**BASE, **change})


def test_key_changes_with_each_thing_a_stage_is_computed_from():
    k = key()
    assert len(k) == 64 and k == key()  # a pure function of its arguments
    changed = [key(stage="mlp"), key(version=2), key(config={"recipe": {"hidden_units": 17, "steps": 100}}),
               key(seed=1), key(inputs={"prepared": "b" * 64}), key(inputs={"prepared": "a" * 64, "x": "e" * 64}),
               key(data="e" * 64), key(code="e" * 64)]
    assert len(set(changed)) == len(changed) and k not in changed


def test_key_ignores_what_does_not_change_the_result():
    # dict order, tuples against lists, and a dataclass against its dict are one config
    same = key(config={"recipe": {"steps": 100, "hidden_units": 16}}, inputs={"prepared": "a" * 64})
    assert same == key()
    solver = MpcSolver()
    assert key(config=solver) == key(config=dataclasses.asdict(solver))
    assert key(config={"grid": (10, 100)}) == key(config={"grid": [10, 100]})


def test_code_id_hashes_the_package_source_not_its_mtimes(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    (pkg / "notes.txt").write_text("not code")
    first = store.code_id.__wrapped__(str(pkg))
    os.utime(pkg / "a.py", (1, 1))
    (pkg / "notes.txt").write_text("still not code")
    assert store.code_id.__wrapped__(str(pkg)) == first
    (pkg / "a.py").write_text("x = 2\n")
    edited = store.code_id.__wrapped__(str(pkg))
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").rename(pkg / "sub" / "c.py")
    renamed = store.code_id.__wrapped__(str(pkg))
    assert len({first, edited, renamed}) == 3
    assert store.code_id() == store.code_id.__wrapped__(os.path.dirname(store.__file__))


def _write_json(value):
    def write(tmp):
        with open(os.path.join(tmp, "value.json"), "w") as fh:
            json.dump(value, fh)
    return write


def test_an_interrupted_write_leaves_no_entry(tmp_path):
    st = store.Store(tmp_path / "store")

    def half(tmp):
        _write_json({"rms": 1.0})(tmp)
        raise Killed  # killed mid-write, after the value but before the marker

    with pytest.raises(Killed):
        st.put(key(), {"stage": "relu-net"}, half)
    assert not st.has(key()) and st.open(key()) is None
    assert os.listdir(st.root) == []  # not even the temporary sibling
    assert st.entries() == []


def test_a_second_writer_of_a_key_loses_harmlessly(tmp_path):
    st = store.Store(tmp_path / "store")

    def first(tmp):  # another run writes the same key while this one is still writing
        st.put(key(), {"stage": "relu-net"}, _write_json({"by": "the other run"}))
        _write_json({"by": "this run"})(tmp)

    path = st.put(key(), {"stage": "relu-net"}, first)
    assert path == st.path(key()) and os.listdir(st.root) == [key()]
    assert json.load(open(os.path.join(path, "value.json"))) == {"by": "the other run"}
    assert st.marker(key())["stage"] == "relu-net" and st.marker(key())["key"] == key()


def test_stage_results_round_trip_bit_for_bit(tmp_path, toy_parts):
    prepared = pipeline.prepare(toy_parts, 50.0, 0.2, 0, (6, 3, 3))
    params, _ = training.fit("quadratic-lag", prepared)
    value = {"rows": [{"n": 16, "val_rms": 0.25, "nan": float("nan"), "inf": float("inf")}],
             "grid": (10, 100), "activity": np.linspace(0, 1, 7, dtype=np.float32), "count": np.int64(3),
             "fits": {"quadratic-lag": Fitted("quadratic-lag", params, {"ridge": None}, {"seconds": 1.5})}}
    save_value(str(tmp_path), value)
    back = load_value(str(tmp_path))
    assert back["grid"] == (10, 100) and back["count"] == 3 and back["rows"][0]["val_rms"] == 0.25
    assert np.isnan(back["rows"][0]["nan"]) and back["rows"][0]["inf"] == float("inf")
    assert back["activity"].dtype == np.float32
    np.testing.assert_array_equal(back["activity"], value["activity"])
    fit = back["fits"]["quadratic-lag"]
    assert fit.model == "quadratic-lag" and fit.config == {"ridge": None} and fit.facts == {"seconds": 1.5}
    assert fit.params.coef.dtype == np.asarray(params.coef).dtype
    np.testing.assert_array_equal(np.asarray(fit.params.coef), np.asarray(params.coef))
    assert fit.params.info_dict() == params.info_dict() and fit.params.model == params.model
    with pytest.raises(TypeError, match="dict keys"):
        save_value(str(tmp_path / "x"), {1: "int key"})


def _entry(st, k, stage, used):
    st.put(k, {"stage": stage}, _write_json({}))
    os.utime(os.path.join(st.path(k), store.MARKER), (used, used))


def test_gc_removes_only_helijax_entries_by_last_use(tmp_path):
    st = store.Store(tmp_path / "store")
    now = time.time()
    _entry(st, key(seed=1), "mlp", now - 10 * 86400)
    _entry(st, key(seed=2), "mpc", now - 1 * 86400)
    foreign = tmp_path / "store" / "mine"
    foreign.mkdir()
    (foreign / "entry.json").write_text('{"not": "helijax"}')
    (tmp_path / "store" / "notes.txt").write_text("keep")
    assert [e.stage for e in st.entries()] == ["mlp", "mpc"]  # oldest use first
    assert st.gc(older_than_days=5) == [st.path(key(seed=1))]
    assert [e.stage for e in st.entries()] == ["mpc"]
    assert st.gc(everything=True) == [st.path(key(seed=2))]
    assert sorted(os.listdir(st.root)) == ["mine", "notes.txt"]
    with pytest.raises(store.StoreError, match="--older-than DAYS or --all"):
        st.gc()


def test_opening_an_entry_records_its_use(tmp_path):
    st = store.Store(tmp_path / "store")
    _entry(st, key(), "relu-net", 1000.0)
    assert st.entries()[0].last_used == 1000.0
    assert st.open(key()) == st.path(key())
    assert st.entries()[0].last_used > time.time() - 60


def test_store_ls_and_gc_commands(tmp_path, capsys):
    st = store.Store(tmp_path / "store")
    _entry(st, key(seed=1), "hidden-unit-sweep", time.time() - 3 * 86400)
    assert main(["store", "--store", st.root, "ls"]) == 0
    out = capsys.readouterr().out
    assert f"{st.root}: 1 entries" in out and key(seed=1) in out and "hidden-unit-sweep" in out and "3.0 d" in out
    assert main(["store", "--store", st.root, "gc", "--older-than", "4"]) == 0
    assert "removed 0 entries" in capsys.readouterr().out and st.has(key(seed=1))
    assert main(["store", "--store", st.root, "gc", "--all"]) == 0
    assert "removed 1 entries" in capsys.readouterr().out and not st.has(key(seed=1))
    with pytest.raises(SystemExit):
        main(["store", "--store", st.root, "gc"])  # says what to remove
    assert "one of the arguments --older-than --all is required" in capsys.readouterr().err


def test_default_store_sits_beside_the_data_cache(monkeypatch, tmp_path):
    monkeypatch.delenv(store.ENV, raising=False)
    assert store.default_root(str(tmp_path / "data")) == str(tmp_path / "store")
    monkeypatch.setenv(store.ENV, str(tmp_path / "elsewhere"))
    assert store.default_root(str(tmp_path / "data")) == str(tmp_path / "elsewhere")


def test_a_store_path_that_is_a_file_is_one_line(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(store.StoreError, match="is not a directory"):
        store.Store(tmp_path / "f")


def test_a_work_dir_is_fixed_locked_and_kept_until_its_entry_is_written(tmp_path):
    st = store.Store(tmp_path / "store")
    with st.work_dir(key()) as first:
        assert first == os.path.join(st.root, store.WORK, key())
        open(os.path.join(first, "checkpoint"), "w").close()
        with st.work_dir(key()) as other:  # the same stage computed by a second run at once: apart, no resume
            assert other != first and os.listdir(other) == []
            st.finish_work(key(), other)
        assert os.listdir(first) == ["checkpoint"]  # the second run's end leaves the first run's work alone
        assert st.gc(everything=True) == []  # held by a run: not removed
    with st.work_dir(key()) as again:  # a killed run's checkpoints wait for the next run
        assert again == first and os.listdir(again) == ["checkpoint"]
    assert st.gc(older_than_days=1) == []  # used just now
    assert st.gc(everything=True) == [first] and not os.path.exists(first)
    with st.work_dir(key()) as done:
        st.finish_work(key(), done)
    assert os.listdir(os.path.join(st.root, store.WORK)) == []
