"""Nothing lost, no tracebacks: --out rules of fit/evaluate/reproduce, corrupt runs, resume identity and
corrupt checkpoints, finite blow-ups, and argument domains. Each CLI case asserts the exit code, the one
line on stderr, and that pre-existing files are unchanged."""

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import configs, study
from helijax.cli import main
from helijax.data import pipeline
from helijax.data.dataset import save_dataset
from helijax.outputs import OutputError
from helijax.training import loop, relu_data, relu_fit, relu_step
from helijax.training.checkpoints import Checkpoints

from helpers import lock_folder, tree_digest

TINY_RELU = ["--recipe", "tiny", "--hidden-units", "8", "--steps", "100", "--checkpoint-every", "50", "--quiet"]


def one_line(argv, capsys) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, (rc, err)
    return err


@pytest.fixture(scope="module")
def data_dir(toy_parts, tmp_path_factory):
    path = tmp_path_factory.mktemp("rel") / "data"
    save_dataset(toy_parts, path)
    return path


@pytest.fixture(scope="module")
def relu_run(data_dir):
    run = data_dir.parent / "relu"
    assert main(["fit", "relu-net", "--data", str(data_dir), "--out", str(run), *TINY_RELU]) == 0
    return run


@pytest.fixture(scope="module")
def la_run(data_dir):
    run = data_dir.parent / "la"
    assert main(["fit", "linear-accel", "--data", str(data_dir), "--out", str(run)]) == 0
    return run


# ----------------------------------------------------------------------------- --out


def test_fit_refuses_an_existing_run_a_dataset_and_a_file(data_dir, la_run, tmp_path, capsys):
    before = tree_digest(la_run)
    assert "--overwrite" in one_line(["fit", "linear-accel", "--data", str(data_dir), "--out", str(la_run)], capsys)
    assert tree_digest(la_run) == before
    data_before = tree_digest(data_dir)
    err = one_line(["fit", "linear-accel", "--data", str(data_dir), "--out", str(data_dir), "--overwrite"], capsys)
    assert "is a helijax dataset" in err and tree_digest(data_dir) == data_before
    (tmp_path / "f").write_text("keep")
    err = one_line(["fit", "linear-accel", "--data", str(data_dir), "--out", str(tmp_path / "f")], capsys)
    assert "not a directory" in err and (tmp_path / "f").read_text() == "keep"


def test_fit_overwrite_replaces_a_run_only_when_complete(data_dir, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["fit", "linear-accel", "--data", str(data_dir), "--out", str(run)]) == 0
    first = json.loads((run / "model.json").read_text())
    assert main(["fit", "linear-lag", "--data", str(data_dir), "--out", str(run), "--overwrite"]) == 0
    assert json.loads((run / "model.json").read_text())["model"] == "linear-lag" != first["model"]
    assert sorted(p for p in os.listdir(tmp_path) if p.startswith(".")) == []  # no staging left behind
    capsys.readouterr()  # the successful fits' own warnings (this data's parts are too short for 5 s rollouts)
    # a failing fit (bad data) leaves the old run exactly as it was
    before = tree_digest(run)
    one_line(["fit", "linear-accel", "--data", str(tmp_path / "nodata"), "--out", str(run), "--overwrite"], capsys)
    assert tree_digest(run) == before


def test_evaluate_checks_out_and_every_run_before_writing(data_dir, la_run, tmp_path, capsys):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("notes")
    before = tree_digest(la_run)
    err = one_line(["evaluate", str(la_run), "--data", str(data_dir), "--out", str(tmp_path / "mine")], capsys)
    assert "not a helijax output" in err
    assert tree_digest(la_run) == before  # the run's metrics were not rewritten before the refusal
    err = one_line(["evaluate", str(la_run), str(tmp_path / "nope"), "--data", str(data_dir)], capsys)
    assert "no such run directory" in err and tree_digest(la_run) == before
    assert main(["evaluate", str(la_run), "--data", str(data_dir), "--out", str(tmp_path / "cmp")]) == 0
    assert json.loads((tmp_path / "cmp" / "comparison.json").read_text())["models"] == ["linear-accel"]
    capsys.readouterr()  # the successful evaluate's own warnings
    assert "--overwrite" in one_line(["evaluate", str(la_run), "--data", str(data_dir), "--out",
                                      str(tmp_path / "cmp")], capsys)


def test_reproduce_refuses_before_any_work(data_dir, tmp_path):
    config = configs.tiny()
    out = tmp_path / "reports"
    target = study.report_dir(config, 0, "fast", "data", str(out))
    os.makedirs(target)
    (open(os.path.join(target, "notes.txt"), "w")).write("mine")
    with pytest.raises(OutputError, match=r"exists and is not a helijax output \(no .*\); refusing to write a report"):
        study.run_study(config, data_dir=str(data_dir), out_root=str(out), progress=False)
    assert os.listdir(target) == ["notes.txt"]


# ----------------------------------------------------------------------------- corrupt runs


@pytest.mark.parametrize("damage", ["truncated_npz", "no_prepare", "horizon", "list", "params_shape"])
def test_corrupt_runs_are_one_line(data_dir, relu_run, tmp_path, capsys, damage):
    run = tmp_path / "run"
    shutil.copytree(relu_run, run, ignore=shutil.ignore_patterns("checkpoints"))
    meta_path = run / "model.json"
    meta = json.loads(meta_path.read_text())
    if damage == "truncated_npz":
        data = (run / "params.npz").read_bytes()
        (run / "params.npz").write_bytes(data[: len(data) // 3])
    elif damage == "no_prepare":
        meta.pop("prepare")
    elif damage == "horizon":
        meta["prepare"]["horizon_s"] = 0.2
    elif damage == "list":
        meta = [meta]
    else:
        meta["description"]["base"]["num_lags"] = 3
    if damage != "truncated_npz":
        meta_path.write_text(json.dumps(meta))
    err = one_line(["evaluate", str(run), "--data", str(data_dir)], capsys)
    want = {"truncated_npz": "params.npz", "no_prepare": "prepare", "horizon": "lags", "list": "JSON object",
            "params_shape": "params.npz"}[damage]
    assert want in err, err
    assert not (run / "metrics.json").exists()


# ----------------------------------------------------------------------------- resume


@pytest.mark.parametrize("change,field", [(["--seed", "1"], "split_seed"), (["--horizon", "0.4"], "horizon_s"),
                                          (["--hidden-units", "9"], "config.hidden_units")])
def test_resume_with_another_run_is_refused_naming_the_field(data_dir, relu_run, capsys, change, field):
    before = tree_digest(relu_run)
    args = ["fit", "relu-net", "--data", str(data_dir), "--out", str(relu_run), *TINY_RELU, "--resume"]
    i = args.index(change[0]) if change[0] in args else None
    if i is not None:
        args[i + 1] = change[1]
    else:
        args += change
    err = one_line(args, capsys)
    assert "refusing to resume" in err and field in err, err
    assert tree_digest(relu_run) == before


def test_resume_with_other_data_is_refused(toy_parts, relu_run, tmp_path, capsys):
    other = tmp_path / "other"
    save_dataset(toy_parts.select(np.arange(8)), other)
    err = one_line(["fit", "relu-net", "--data", str(other), "--out", str(relu_run), *TINY_RELU, "--resume"],
                   capsys)
    assert "refusing to resume" in err and "data" in err


@pytest.fixture(scope="module")
def small(toy_parts):
    prepared = pipeline.prepare(toy_parts, 50.0, 0.1, 0)
    recipe = configs.tiny_recipe(hidden_units=8, steps=150, chunk=50, eval_every=50, checkpoint_every=50,
                                 max_to_keep=3)
    _, data, val = relu_data.prepare_data(prepared, recipe)
    return recipe, data, val


def _run(small, directory, resume=False, on_chunk=None):
    recipe, data, val = small
    state = relu_step.init_state(relu_data.init_heads(data, recipe, jax.random.PRNGKey(1)), recipe)
    ckpt = Checkpoints(directory, {"config": dataclasses.asdict(recipe)}, max_to_keep=3, resume=resume)
    try:
        return loop.train(relu_fit.Trainer(recipe, data, val), state, jax.random.PRNGKey(2), checkpoints=ckpt,
                          progress=False, on_chunk=on_chunk)
    finally:
        ckpt.close()


def _kill_at(step):
    def kill(s):
        if s == step:
            raise KeyboardInterrupt

    return kill


CORRUPTIONS = ["truncate_data", "truncate_manifest", "truncate_metadata", "zero_data", "zero_manifest",
               "zero_metadata"]


@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")  # tensorstore's closed-loop reads
@pytest.mark.parametrize("how", CORRUPTIONS)
def test_corrupt_newest_checkpoint_falls_back_to_an_intact_one(small, tmp_path, how):
    whole = _run(small, tmp_path / "whole")
    with pytest.raises(KeyboardInterrupt):
        _run(small, tmp_path / "b", on_chunk=_kill_at(100))  # checkpoints at 50 and 100
    state_dir = tmp_path / "b" / "100" / "state"
    kind, part = how.split("_")
    files = {"data": [p for p in state_dir.rglob("*") if p.is_file() and p.parent.name == "d"],
             "manifest": list(state_dir.rglob("manifest.ocdbt")),
             "metadata": [state_dir / "_METADATA", tmp_path / "b" / "100" / "_CHECKPOINT_METADATA"]}[part]
    assert files
    for f in files:
        size = f.stat().st_size
        f.write_bytes(f.read_bytes()[: size // 2] if kind == "truncate" else b"\0" * size)
    with pytest.warns(UserWarning, match="resuming from step 50"):
        resumed = _run(small, tmp_path / "b", resume=True)
    assert resumed.resumed_from == 50
    for a, b in zip(jax.tree.leaves(whole.best_params), jax.tree.leaves(resumed.best_params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _cli(argv, driver=None) -> tuple[int, list[str]]:
    """``helijax ARGV`` in a fresh interpreter (``driver``: Python code that runs it): ``-> (exit code, stderr
    lines)``, everything written to stderr, by orbax's and tensorstore's threads and at exit too."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    code = ["-m", "helijax.cli"] if driver is None else ["-c", driver]
    out = subprocess.run([sys.executable, *code, *map(str, argv)], env=env, cwd=root, capture_output=True,
                         text=True, timeout=600)
    return out.returncode, out.stderr.strip().splitlines()


def test_resume_over_a_corrupt_manifest_prints_only_helijax_lines(data_dir, relu_run, tmp_path):
    """Before: the one warning came among tensorstore's 'Event loop is closed' tracebacks (and orbax's absl logs)."""
    run = tmp_path / "run"
    shutil.copytree(relu_run, run)
    for f in (run / "checkpoints" / "100").rglob("manifest.ocdbt"):
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    rc, err = _cli(["fit", "relu-net", "--data", data_dir, "--out", run, *TINY_RELU, "--resume"])
    assert rc == 0 and err, err
    assert re.fullmatch(rf"helijax: warning: {re.escape(str(run / 'checkpoints'))}: newest checkpoint unreadable "
                        r"\(step 100 \(ValueError: .*\)\); resuming from step 50 and removing the unreadable ones",
                        err[0]), err
    fit = json.loads((run / "model.json").read_text())["fit"]
    assert err[1:-1] == [f"helijax fit: warning: {w}" for w in fit["warnings"]], err  # the fit's own, as recorded
    assert re.fullmatch(r"helijax fit: warning: no validation rollouts \(.*\)", err[-1]), err  # toy parts are 4 s
    with np.load(relu_run / "params.npz") as whole, np.load(run / "params.npz") as resumed:
        assert sorted(whole) == sorted(resumed)
        for k in whole:
            np.testing.assert_array_equal(resumed[k], whole[k])


# The run's checkpoint folder turns read-only right after its first checkpoint (step 50).
_LOCKED_AFTER_FIRST_SAVE = f"""
import sys
sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r})
from helijax import cli
from helijax.training.checkpoints import Checkpoints
from helpers import lock_folder
save = Checkpoints.save

def save_then_lock(self, *args):
    save(self, *args)
    lock_folder(self.directory, True)

Checkpoints.save = save_then_lock
sys.exit(cli.main(sys.argv[1:]))
"""


def test_a_checkpoint_folder_made_read_only_mid_run_is_one_line(data_dir, tmp_path):
    """Before: orbax's "coroutine '_async_serialize_shardings' was never awaited" and its source line came first."""
    probe = tmp_path / "probe"
    probe.mkdir()
    try:
        lock_folder(probe, True)
    except (OSError, subprocess.CalledProcessError) as e:
        pytest.skip(f"cannot make a folder read-only here ({e})")
    try:
        with pytest.raises(PermissionError):
            (probe / "f").mkdir()
    finally:
        lock_folder(probe, False)
    run = tmp_path / "run"
    try:
        rc, err = _cli(["fit", "relu-net", "--data", data_dir, "--out", run, *TINY_RELU], _LOCKED_AFTER_FIRST_SAVE)
    finally:
        if (run / "checkpoints").exists():
            lock_folder(run / "checkpoints", False)
    assert rc == 2 and len(err) == 1, err
    assert re.fullmatch(rf"helijax fit: error: {re.escape(str(run / 'checkpoints'))}: cannot write checkpoint step "
                        r"100 \(PermissionError: (Permission denied|Operation not permitted)\); the last intact "
                        r"checkpoint, step 50, is kept; make the folder writable and rerun with --resume", err[0]), err
    assert sorted(os.listdir(run / "checkpoints")) == ["50", "run.json"]


def test_history_is_saved_with_its_checkpoint(small, tmp_path):
    with pytest.raises(KeyboardInterrupt):
        _run(small, tmp_path / "h", on_chunk=_kill_at(100))
    resumed = _run(small, tmp_path / "h", resume=True)
    assert [h["step"] for h in resumed.history] == [0, 50, 100, 150]


# ----------------------------------------------------------------------------- training that cannot end worse


def test_finite_blow_up_stops_with_a_clear_message(data_dir, tmp_path, capsys):
    args = ["fit", "relu-net", "--data", str(data_dir), "--out", str(tmp_path / "r"), "--recipe", "paper",
            "--hidden-units", "8", "--steps", "300", "--checkpoint-every", "50", "--learning-rate", "1e6", "--quiet"]
    err = one_line(args, capsys)
    assert "blew up" in err or "diverged" in err, err
    assert "--learning-rate" in err
    assert not (tmp_path / "r" / "model.json").exists()


def test_a_fit_that_fails_before_its_first_checkpoint_leaves_nothing(data_dir, tmp_path, capsys):
    """The rerun with a lower rate must not be refused by our own leftover run.json."""
    out = tmp_path / "r"
    args = ["fit", "relu-net", "--data", str(data_dir), "--out", str(out), "--recipe", "paper", "--hidden-units", "8",
            "--steps", "300", "--checkpoint-every", "300", "--learning-rate", "1e6", "--quiet"]
    err = one_line(args, capsys)
    assert ("blew up" in err or "diverged" in err) and not out.exists(), err
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    args[5] = str(mine)  # an existing foreign directory is refused before any work, and left as it was
    assert "refusing" in one_line(args, capsys) and (mine / "notes.txt").read_text() == "keep"


class _WorseningTrainer:
    """Every step moves group 0 slowly away from its optimum and group 1 towards it (validation |params − target|,
    slowly enough that group 0 never trips the ×10 blow-up guard)."""

    has_validation = True

    def __init__(self):
        self.schedule = loop.Schedule(name="worsening", steps=40, chunk=10, eval_every=10, checkpoint_every=40,
                                      groups=2)

    def advance(self, state, run_key, length):
        params = state.params + jnp.asarray([0.05, -1.0]) * length
        return state.replace(step=state.step + length, params=params), {"loss": jnp.ones((length, 2))}

    def val_score(self, params):
        return np.abs(np.asarray(params) - np.asarray([-1.0, -35.0]))

    def summary(self, metrics):
        return {}


def test_best_on_validation_includes_the_untrained_start():
    """Group 0 only gets worse, so its best is the untrained start; group 1 keeps improving until step 30."""
    state = loop.TrainState(step=jnp.zeros((), jnp.int32), params=jnp.zeros(2), opt_state=())
    result = loop.train(_WorseningTrainer(), state, jax.random.PRNGKey(0), progress=False)
    assert result.history[0]["step"] == 0 and result.history[0]["val"] == [1.0, 35.0]
    assert result.best_step.tolist() == [0, 30]
    np.testing.assert_array_equal(np.asarray(result.best_params), [0.0, -30.0])
    np.testing.assert_array_equal(result.best_score, [1.0, 5.0])


# ----------------------------------------------------------------------------- arguments


@pytest.mark.parametrize("argv,flag", [
    (["fit", "linear-accel", "--rate", "0"], "--rate"),
    (["fit", "relu-net", "--checkpoint-every", "0"], "--checkpoint-every"),
    (["fit", "linear-accel", "--ridge", "nan"], "--ridge"),
    (["fit", "linear-accel", "--ridge", "-1"], "--ridge"),
    (["fit", "relu-deep", "--deep-steps", "0"], "--deep-steps"),
    (["fit", "relu-deep", "--deep-depth", "-1"], "--deep-depth"),
    (["fit", "relu-deep", "--deep-depth", "0"], "--deep-depth"),
    (["fit", "linear-accel", "--seed", "-1"], "--seed"),
    (["fit", "relu-net", "--hidden-units", "0"], "--hidden-units"),
    (["fit", "relu-net", "--learning-rate", "inf"], "--learning-rate"),
    (["reproduce", "--seed", "-3"], "--seed"),
    (["simulate", "--seed", "x"], "--seed"),
])
def test_numeric_flags_reject_values_outside_their_domain(argv, flag, capsys):
    if argv[0] == "fit":
        argv = argv + ["--data", "d", "--out", "o"]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and len(err.strip().splitlines()) == 1, err


def test_a_flag_for_another_model_is_an_error(data_dir, tmp_path, capsys):
    err = one_line(["fit", "linear-accel", "--data", str(data_dir), "--out", str(tmp_path / "r"),
                    "--hidden-units", "10"], capsys)
    assert "--hidden-units does not apply to linear-accel" in err and not (tmp_path / "r").exists()


def test_empty_validation_split_warns_and_is_recorded(toy_parts, tmp_path, capsys):
    few = tmp_path / "few"
    save_dataset(toy_parts.select(np.arange(2)), few)  # 2 parts: the split leaves val (and test) empty
    rc = main(["fit", "linear-accel", "--data", str(few), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 0 and "warning: the val split is empty" in err
    assert any("val split is empty" in w for w in json.loads((tmp_path / "r" / "model.json").read_text())["fit"][
        "warnings"])


def test_helijax_warnings_print_as_one_line_under_the_cli(capsys):
    from helijax import cli

    inside = os.path.join(cli._PACKAGE_DIR, "training", "checkpoints.py")
    cli._one_line_warning(UserWarning("newest checkpoint unreadable"), UserWarning, inside, 1)
    assert capsys.readouterr().err == "helijax: warning: newest checkpoint unreadable\n"
    cli._one_line_warning(UserWarning("other"), UserWarning, "/elsewhere/lib.py", 7)
    assert "lib.py:7: UserWarning: other" in capsys.readouterr().err
