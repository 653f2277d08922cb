"""Nothing lost through --out: staged writes, markers, --overwrite, refusals before any work."""

import os
import stat

import numpy as np
import pytest

from helijax import outputs
from helijax.cli import main
from helijax.data.dataset import load_dataset, save_dataset

from helpers import tree_digest


def one_line_error(argv, capsys) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, (rc, err)
    return err


@pytest.fixture()
def small_parts(toy_parts):
    return toy_parts.select(np.arange(3))


def test_save_refuses_a_directory_of_foreign_files(small_parts, tmp_path):
    target = tmp_path / "mine"
    target.mkdir()
    (target / "notes.txt").write_text("my notes")
    before = tree_digest(target)
    with pytest.raises(outputs.OutputError, match="not a helijax output"):
        save_dataset(small_parts, target)
    assert tree_digest(target) == before
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]  # no staging directory left behind


def test_save_refuses_a_regular_file_even_with_overwrite(small_parts, tmp_path):
    target = tmp_path / "file.npz"
    target.write_bytes(b"precious")
    with pytest.raises(outputs.OutputError, match="not a directory"):
        save_dataset(small_parts, target, overwrite=True)
    assert target.read_bytes() == b"precious"


def test_existing_dataset_is_replaced_only_with_overwrite(small_parts, toy_parts, tmp_path):
    target = tmp_path / "d"
    save_dataset(small_parts, target)
    before = tree_digest(target)
    with pytest.raises(outputs.OutputError, match="--overwrite"):
        save_dataset(toy_parts, target)
    assert tree_digest(target) == before
    save_dataset(toy_parts, target, overwrite=True)
    assert load_dataset(target).num_parts == toy_parts.num_parts


def test_empty_directory_is_used_and_permissions_follow_the_umask(small_parts, tmp_path):
    target = tmp_path / "empty"
    target.mkdir()
    old = os.umask(0o022)
    try:
        save_dataset(small_parts, target)
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o755
    assert stat.S_IMODE(os.stat(target / "parts.npz").st_mode) == 0o644


def test_unwritable_parent_is_refused(small_parts, tmp_path, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    if os.geteuid() == 0:  # root writes anywhere (CI runs as root): let os.access answer as for a user
        real = os.access
        monkeypatch.setattr(os, "access", lambda path, mode, **kw: (
            False if mode & os.W_OK and os.path.realpath(path) == str(locked.resolve()) else real(path, mode, **kw)))
    try:
        with pytest.raises(outputs.OutputError, match="not writable"):
            save_dataset(small_parts, locked / "d")
    finally:
        locked.chmod(0o755)


def test_parent_that_is_a_file_is_refused_before_work(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(outputs.OutputError, match="not a directory"):
        outputs.check_target(tmp_path / "f" / "d", "dataset")


def test_a_dataset_is_not_a_run(small_parts, tmp_path):
    save_dataset(small_parts, tmp_path / "d")
    with pytest.raises(outputs.OutputError, match="is a helijax dataset"):
        outputs.check_target(tmp_path / "d", "run", overwrite=True)


def test_staged_block_failure_leaves_the_old_output(small_parts, tmp_path):
    target = tmp_path / "d"
    save_dataset(small_parts, target)
    before = tree_digest(target)
    with pytest.raises(RuntimeError):
        with outputs.staged(target, "dataset", overwrite=True) as tmp:
            (open(os.path.join(tmp, "partial"), "w")).write("half")
            raise RuntimeError("crash mid-write")
    assert tree_digest(target) == before
    assert sorted(os.listdir(tmp_path)) == ["d"]


def test_cli_simulate_refuses_a_directory_with_other_files(tmp_path, capsys):
    target = tmp_path / "d"
    target.mkdir()
    (target / "keep.txt").write_text("keep")
    before = tree_digest(target)
    err = one_line_error(["simulate", "--preset", "tiny", "--out", str(target), "--no-progress"], capsys)
    assert str(target) in err and "refusing" in err
    assert tree_digest(target) == before


def test_cli_import_onto_its_own_source_keeps_the_raw_logs(tmp_path, capsys):
    flights = tmp_path / "flights" / "hover_1"
    flights.mkdir(parents=True)
    (flights / "smoother.txt").write_text("0 1000.0 " + " ".join(["0"] * 22) + "\n")
    (flights / "controls.txt").write_text("0 1000.0 0 0 0 0\n")
    root = tmp_path / "flights"
    before = tree_digest(root)
    err = one_line_error(["import-stanford", str(root), "--out", str(root)], capsys)
    assert str(root) in err
    assert tree_digest(root) == before


def test_bench_refuses_a_folder_that_is_not_a_benchmark_result_before_any_work(tmp_path, capsys):
    from experiments import bench

    (tmp_path / "notes.txt").write_text("mine")
    assert bench.main(["--out", str(tmp_path), "--only", "no_such_benchmark"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"bench: error: {tmp_path}: exists and is not a helijax output (no bench.json); refusing to " \
                  "write a bench there" and (tmp_path / "notes.txt").read_text() == "mine"
