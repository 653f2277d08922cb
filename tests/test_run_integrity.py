"""A run is self-contained and finite, every damaged or foreign file is one line, and helijax never touches a
file it did not create. Each CLI case asserts the exit code, the one line on stderr, and that the files already
there are unchanged."""

import asyncio
import json
import os
import shutil
import sys
import types
import zipfile

import numpy as np
import pytest

import helijax
from helijax import configs, evaluation, outputs, runs
from helijax.cli import main
from helijax.commands import fit as fit_command
from helijax.data import pipeline
from helijax.data.dataset import save_dataset
from helijax.errors import HelijaxError
from helijax.training.checkpoints import Checkpoints

from helpers import tree_digest


def one_line(argv, capsys) -> str:
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:
        rc = e.code
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, (rc, err)
    return err


@pytest.fixture(scope="module")
def root(toy_parts, tmp_path_factory):
    """A dataset, two fitted runs (linear-lag with 25 lags, linear-accel with none) and an export of the first."""
    root = tmp_path_factory.mktemp("integrity")
    save_dataset(toy_parts, root / "data")
    for name in ("linear-lag", "linear-accel"):
        assert main(["fit", name, "--data", str(root / "data"), "--out", str(root / name)]) == 0
    assert main(["export", str(root / "linear-lag"), "--out", str(root / "ll.hjx")]) == 0
    return root


def _copy(root, tmp_path, name="linear-lag"):
    run = tmp_path / "run"
    shutil.copytree(root / name, run)
    return run, json.loads((run / "model.json").read_text())


def _write_meta(run, meta, rehash: bool):
    """Write an edited model.json; ``rehash`` makes its digests match again (only the edit itself is wrong)."""
    if rehash:
        meta["params_sha256"] = runs.file_hash(run / meta.get("arrays", "params.npz")) \
            if os.path.isfile(run / str(meta.get("arrays"))) else meta["params_sha256"]
        meta["run_sha256"] = runs.identity_hash(meta)
    (run / "model.json").write_text(json.dumps(meta))


def _refused(root, run, capsys, want: str):
    """load_model, evaluate and export all refuse ``run`` with one line containing ``want``; nothing is written."""
    before = tree_digest(run.parent)
    with pytest.raises(HelijaxError, match=want):
        helijax.load_model(run)
    assert want in one_line(["evaluate", run, "--data", root / "data"], capsys)
    assert want in one_line(["export", run, "--out", run.parent / "x.hjx"], capsys)
    assert tree_digest(run.parent) == before


# ----------------------------------------------------------------------------- 2. a run is self-contained


@pytest.mark.parametrize("where", ["parent", "other-run", "absolute", "symlink", "the-run-itself", "not-a-name"])
def test_every_path_a_run_names_stays_inside_it(root, tmp_path, capsys, where):
    run, meta = _copy(root, tmp_path)
    other = root / "linear-accel" / "params.npz"
    if where == "symlink":  # the name is the run's own, but the file it resolves to is not
        os.remove(run / "params.npz")
        os.symlink(other, run / "params.npz")
    else:
        meta["arrays"] = {"parent": "../params.npz", "other-run": os.path.relpath(other, run), "absolute": str(other),
                          "the-run-itself": ".", "not-a-name": ["params.npz"]}[where]
        _write_meta(run, meta, rehash=False)
    want = "must name a file of the run" if where == "not-a-name" else "points outside the run directory"
    _refused(root, run, capsys, want)


def test_parameters_replaced_after_the_fit_are_refused(root, tmp_path, capsys):
    run, meta = _copy(root, tmp_path)
    other, _ = _copy(root, tmp_path / "o")
    arrays = dict(np.load(run / "params.npz"))
    np.savez(run / "params.npz", **{k: a * 1.01 for k, a in arrays.items()})  # same shapes, other values
    _refused(root, run, capsys, "does not match the params_sha256")
    shutil.copy(other / "params.npz", run / "params.npz")  # restored: loads again
    assert helijax.load_model(run).name == "linear-lag"


@pytest.mark.parametrize("edit", ["horizon_s", "prepare.rate_hz", "rate_hz", "controls-renamed", "controls-count",
                                  "window_len"])
def test_an_edited_identity_is_refused(root, tmp_path, capsys, edit):
    # linear-accel has no lags: its shapes cannot tell an edited horizon; the recorded digest can
    run, meta = _copy(root, tmp_path, "linear-accel" if edit in ("horizon_s", "controls-renamed") else "linear-lag")
    if edit == "horizon_s":
        meta["prepare"]["horizon_s"] = 0.3
    elif edit == "prepare.rate_hz":
        meta["prepare"]["rate_hz"] = 100.0
    elif edit == "rate_hz":
        meta["rate_hz"] = 25.0
    elif edit == "controls-renamed":
        meta["controls"] = ["a", "b", "c", "d"]
    elif edit == "controls-count":
        meta["controls"] = meta["controls"][:3]
    else:
        meta["window_len"] = 3
    _write_meta(run, meta, rehash=False)
    want = {"horizon_s": "edited after the fit", "prepare.rate_hz": "disagrees with prepare",
            "rate_hz": "disagrees with prepare", "controls-renamed": "edited after the fit",
            "controls-count": "disagree with the parameters", "window_len": "window_len"}
    _refused(root, run, capsys, want[edit])


def test_a_run_without_digests_loads_with_the_other_checks(root, tmp_path):
    """Runs written before the digests existed: documented as loading unchecked by digest (data_specs/runs.md)."""
    run, meta = _copy(root, tmp_path)
    meta.pop("params_sha256")
    meta.pop("run_sha256")
    (run / "model.json").write_text(json.dumps(meta))
    assert helijax.load_model(run).window_len == 26


# ----------------------------------------------------------------------------- 3. non-finite numbers


def _arrays(root):
    with np.load(root / "linear-lag" / "params.npz") as z:
        return [k for k in z.files if z[k].dtype.kind == "f"]


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
def test_a_non_finite_parameter_is_refused_naming_its_array(root, tmp_path, capsys, value):
    for key in _arrays(root):  # each array of the run (one run copy per array)
        run, meta = _copy(root, tmp_path / key.replace("/", "_"))
        arrays = dict(np.load(run / "params.npz"))
        arrays[key] = np.array(arrays[key])
        arrays[key].flat[-1] = value
        np.savez(run / "params.npz", **arrays)
        _write_meta(run, meta, rehash=True)  # a diverged fit records its own NaN faithfully
        want = f"array '{key}' holds {'NaN' if np.isnan(value) else 'inf'}"
        with pytest.raises(HelijaxError, match=want.replace("'", "'")):
            helijax.load_model(run)
    assert want in one_line(["evaluate", run, "--data", root / "data"], capsys)
    assert not (run / "metrics.json").exists()


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_a_non_finite_metric_is_never_written(tmp_path, value):
    path = tmp_path / "metrics.json"
    with pytest.raises(HelijaxError, match=r"metric m\.rms\.fv_z = (nan|inf) is not finite"):
        evaluation.write_metrics(path, {"m": {"rms": {"fv_x": 1.0, "fv_z": value}}})
    assert not path.exists()
    evaluation.write_metrics(path, {"m": {"rms": {"fv_x": 1.0, "fv_z": None}}})  # undefined is null, not refused
    assert json.loads(path.read_text())["m"]["rms"]["fv_z"] is None


@pytest.mark.parametrize("command", ["evaluate", "rollout"])
def test_data_with_another_number_of_controls_is_one_line(root, toy_parts, tmp_path, capsys, command):
    three = toy_parts.__class__(**{**toy_parts.__dict__, "u": toy_parts.u[..., :3],
                                   "control_names": toy_parts.control_names[:3]})
    save_dataset(three, tmp_path / "three")
    out = ["--out", tmp_path / "o"] if command == "rollout" else []
    before = tree_digest(root / "linear-lag")
    err = one_line([command, root / "linear-lag", "--data", tmp_path / "three", "--allow-other-data", *out], capsys)
    assert "has 3 control channels" in err and "fitted with 4" in err
    assert tree_digest(root / "linear-lag") == before and not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- 4. damaged and foreign files


def _member(path, name, data: bytes | None):
    """A copy of the export ``path`` with member ``name`` replaced by ``data`` (None: left out)."""
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    if data is None:
        members.pop(name)
    else:
        members[name] = data
    return members


DAMAGES = {
    "meta-list": ("meta.json", b"[1, 2]", "meta.json holds a list"),
    "meta-garbage": ("meta.json", b"\xff\xfe{", "not a helijax export"),
    "meta-only-version": ("meta.json", b'{"format_version": 1}', "'model' missing"),
    "meta-no-window": ("meta.json", None, "'window_len' missing"),
    "meta-bad-features": ("meta.json", None, "features_per_row"),
    "meta-missing": ("meta.json", None, "no member"),
    "predict-garbage": ("predict.jaxexport", b"\x00garbage" * 10, "member predict.jaxexport is damaged"),
    "predict-truncated": ("predict.jaxexport", None, "member predict.jaxexport is damaged"),
    "predict-missing": ("predict.jaxexport", None, "no member"),
    "step-garbage": ("step.jaxexport", b"\x12\x00\x00\x00" * 5, "member step.jaxexport is damaged"),
    "step-truncated": ("step.jaxexport", None, "member step.jaxexport is damaged"),
    "step-missing": ("step.jaxexport", None, "no member"),
    "not-a-zip": (None, None, "not a helijax export"),
}


def _damaged(root, tmp_path, case) -> str:
    name, data, _ = DAMAGES[case]
    path = tmp_path / "bad.hjx"
    if name is None:
        path.write_bytes((root / "ll.hjx").read_bytes()[:200])
        return path
    with zipfile.ZipFile(root / "ll.hjx") as z:
        meta = json.loads(z.read("meta.json"))
        whole = z.read(name)
    if case == "meta-no-window":
        data = json.dumps({k: v for k, v in meta.items() if k != "window_len"}).encode()
    elif case == "meta-bad-features":
        data = json.dumps({**meta, "features_per_row": 3}).encode()
    elif case.endswith("truncated"):
        data = whole[: len(whole) // 2]
    members = _member(root / "ll.hjx", name, None if case.endswith("missing") else data)
    with zipfile.ZipFile(path, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    return path


@pytest.mark.parametrize("case", list(DAMAGES))
def test_every_member_of_an_export_damaged_is_one_line(root, tmp_path, capsys, case):
    path = _damaged(root, tmp_path, case)
    with pytest.raises(HelijaxError, match=DAMAGES[case][2]) as e:
        helijax.load_exported(path)
    assert "\n" not in str(e.value)
    before = tree_digest(tmp_path)  # export --overwrite onto it: refused, the file unchanged
    err = one_line(["export", root / "linear-lag", "--out", path, "--overwrite"], capsys)
    assert "exists and is not a helijax export" in err and tree_digest(tmp_path) == before


def test_export_never_touches_a_users_temporary_name(root, tmp_path, capsys):
    mine = {"new.hjx.tmp": "my notes", ".new.hjx.tmp": "mine too", ".tmp-x": "and this"}
    for name, text in mine.items():
        (tmp_path / name).write_text(text)
    assert main(["export", str(root / "linear-lag"), "--out", str(tmp_path / "new.hjx")]) == 0
    assert helijax.load_exported(tmp_path / "new.hjx").meta["window_len"] == 26
    assert {n: (tmp_path / n).read_text() for n in mine} == mine
    assert sorted(os.listdir(tmp_path)) == sorted([*mine, "new.hjx"])  # no temporary left behind


def test_atomic_writes_use_a_fresh_name(tmp_path):
    target = tmp_path / "x.json"
    for name in ("x.json.tmp", ".x.json.tmp", ".tmp-"):
        (tmp_path / name).write_text("user")
    outputs.write_text_atomic(target, "{}")
    assert target.read_text() == "{}" and all((tmp_path / n).read_text() == "user"
                                              for n in ("x.json.tmp", ".x.json.tmp", ".tmp-"))
    tmps = {outputs.exclusive_sibling(target) for _ in range(3)}
    assert len(tmps) == 3 and all(os.path.getsize(t) == 0 for t in tmps)


@pytest.mark.parametrize("kind", ["fifo", "directory"])
def test_a_source_that_is_not_a_regular_file_says_so(tmp_path, capsys, kind):
    src = tmp_path / "src.csv"
    os.mkfifo(src) if kind == "fifo" else None
    (tmp_path / "map.toml").write_text("")
    if kind == "fifo":
        err = one_line(["import-log", "--format", "dataflash", src, "--out", tmp_path / "ds"], capsys)
        assert f"{src}: not a regular file (a FIFO)" in err
        err = one_line(["import-log", "--format", "csv", "--columns", src, tmp_path, "--out", tmp_path / "ds"],
                       capsys)
        assert f"{src}: not a regular file (a FIFO)" in err
    else:
        os.mkdir(src)
        err = one_line(["import-log", "--format", "csv", "--columns", src, tmp_path, "--out", tmp_path / "ds"],
                       capsys)
        assert "not a regular file (a directory)" in err
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize("command", ["import-log", "rollout", "evaluate", "fit"])
def test_out_a_symlink_to_an_empty_folder_is_refused_before_the_work(root, tmp_path, capsys, command):
    os.mkdir(tmp_path / "empty")
    os.symlink(tmp_path / "empty", tmp_path / "link")
    argv = {"import-log": ["import-log", "--format", "ulog", tmp_path / "none.ulg"],
            "rollout": ["rollout", root / "linear-lag", "--data", root / "data"],
            "evaluate": ["evaluate", root / "linear-lag", "--data", root / "data"],
            "fit": ["fit", "linear-accel", "--data", root / "data"]}[command]
    before = tree_digest(root / "linear-lag")
    err = one_line([*argv, "--out", tmp_path / "link"], capsys)
    assert f"{tmp_path / 'link'}: is a symbolic link" in err
    assert os.listdir(tmp_path / "empty") == [] and tree_digest(root / "linear-lag") == before


@pytest.mark.parametrize("seconds,want", [("0.001", "shorter than one step"), ("4", "no test part is long enough")])
def test_rollout_lengths_the_data_cannot_give_are_one_line(root, tmp_path, capsys, seconds, want):
    err = one_line(["rollout", root / "linear-lag", "--data", root / "data", "--seconds", seconds,
                    "--out", tmp_path / "o"], capsys)
    assert want in err and not (tmp_path / "o").exists()
    if seconds == "4":
        assert "the longest is 3.84 s" in err and "a rollout needs 4.52 s" in err


# ----------------------------------------------------------------------------- smaller


def test_a_killed_run_restarted_without_resume_is_told_to_resume(root, tmp_path, capsys):
    os.makedirs(tmp_path / "run" / "checkpoints")
    (tmp_path / "run" / "checkpoints" / "run.json").write_text("{}")
    before = tree_digest(tmp_path)
    err = one_line(["fit", "linear-accel", "--data", root / "data", "--out", tmp_path / "run"], capsys)
    assert "stopped before it finished" in err and err.index("--resume") < err.index("--overwrite")
    assert tree_digest(tmp_path) == before


def test_resume_as_another_model_names_the_model_first(tmp_path):
    ckpt = Checkpoints(tmp_path, {"model": "relu-net", "split_seed": 0}, max_to_keep=1, resume=False)
    ckpt.save(1, {"w": np.zeros(2, np.float32)}, [])
    ckpt.close()
    with pytest.raises(HelijaxError, match=r": this run is relu-net, not mlp; refusing"):
        Checkpoints(tmp_path, {"model": "mlp", "split_seed": 1}, max_to_keep=1, resume=True)


def test_reproduce_on_data_too_small_for_the_split_says_so_and_writes_nothing(toy_parts, tmp_path, capsys):
    save_dataset(toy_parts.select(np.arange(2)), tmp_path / "two")
    err = one_line(["reproduce", "--config", "tiny", "--data", tmp_path / "two", "--out", tmp_path / "reports"],
                   capsys)
    assert "2 parts are too few for the study's split" in err and "would get 0 parts" in err
    assert "parts are needed" in err and not (tmp_path / "reports").exists()


def test_fit_names_an_empty_split_and_the_base_fallback(toy_parts):
    prepared = pipeline.prepare(toy_parts.select(np.arange(2)), 50.0, 0.5, 0)
    warnings = fit_command._warnings(prepared, configs.tiny_recipe(base="auto"))
    assert warnings[0] == "the val split is empty: it got 0 of the 2 parts (split 318/152/159 by part; more parts " \
                          "are needed)"
    assert warnings[-1] == ("--base auto chooses each component's base on the validation split, which is empty: "
                            "every component falls back to quadratic-lag")
    assert not fit_command._warnings(pipeline.prepare(toy_parts, 50.0, 0.5, 0), configs.tiny_recipe(base="auto"))
    deep = fit_command._warnings(prepared, configs.tiny_deep(base="auto"))
    assert deep[-1].startswith("--deep-base auto chooses each component's base")


def test_an_unwritable_checkpoint_folder_is_one_line_keeping_the_last_step(tmp_path, monkeypatch):
    """(Root ignores permissions, so the refusal orbax meets on a read-only folder is injected.)"""
    ckpt = Checkpoints(tmp_path, {"model": "relu-net"}, max_to_keep=3, resume=False)
    ckpt.save(50, {"w": np.zeros(2, np.float32)}, [])

    def denied(*args, **kwargs):
        raise ValueError("save failed") from PermissionError(13, "Permission denied", str(tmp_path / "100"))

    monkeypatch.setattr(ckpt.manager, "save", denied)
    with pytest.raises(HelijaxError) as e:
        ckpt.save(100, {"w": np.ones(2, np.float32)}, [])
    assert str(e.value) == (f"{tmp_path}: cannot write checkpoint step 100 (PermissionError: Permission denied); "
                            "the last intact checkpoint, step 50, is kept; make the folder writable and rerun with "
                            "--resume")
    ckpt.close()


def test_resume_over_an_empty_manifest_falls_back_quietly(tmp_path, capfd):
    """An empty manifest.ocdbt (a write cut off) is skipped before tensorstore reads it from its own threads."""
    ckpt = Checkpoints(tmp_path, {"model": "relu-net"}, max_to_keep=3, resume=False)
    for step in (50, 100):
        ckpt.save(step, {"w": np.full(2, step, np.float32)}, [step])
    ckpt.close()
    for f in (tmp_path / "100").rglob("manifest.ocdbt"):
        f.write_bytes(b"")
    ckpt = Checkpoints(tmp_path, {"model": "relu-net"}, max_to_keep=3, resume=True)
    with pytest.warns(UserWarning, match=r"step 100 \(empty 100/.*manifest.ocdbt\)\); resuming from step 50"):
        step, tree, history = ckpt.restore({"w": np.zeros(2, np.float32)})
    ckpt.close()
    assert step == 50 and history == [50] and np.all(np.asarray(tree["w"]) == 50)
    assert "Traceback" not in capfd.readouterr().err


def _unraisable(error: BaseException):
    return types.SimpleNamespace(exc_type=type(error), exc_value=error, exc_traceback=error.__traceback__,
                                 err_msg=None, object=None)


def test_a_resume_drops_only_tensorstore_reads_on_a_closed_loop_until_closed(tmp_path, monkeypatch):
    """After a failed restore, tensorstore's late reads post to orbax's closed loop, reported from its threads
    as unraisable errors at any time; exactly those are dropped while the checkpoints are open."""
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", seen.append)
    ckpt = Checkpoints(tmp_path, {"model": "relu-net"}, max_to_keep=3, resume=False)
    ckpt.save(50, {"w": np.zeros(2, np.float32)}, [50])
    ckpt.close()
    ckpt = Checkpoints(tmp_path, {"model": "relu-net"}, max_to_keep=3, resume=True)
    ckpt.restore({"w": np.zeros(2, np.float32)})
    loop = asyncio.new_event_loop()
    loop.close()
    with pytest.raises(RuntimeError, match="Event loop is closed") as closed:
        loop.call_soon_threadsafe(print)
    other = _unraisable(RuntimeError("Event loop is closed"))  # raised elsewhere: not tensorstore's
    sys.unraisablehook(_unraisable(closed.value))
    sys.unraisablehook(other)
    assert seen == [other]
    ckpt.close()
    assert sys.unraisablehook == seen.append
