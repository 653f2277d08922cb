"""--set PATH=VALUE on the frozen config tree: nested paths, types checked against the field, one-line refusals
naming the path, and the CLI's --print-config."""

import json

import pytest

from helijax import configs, overrides, study
from helijax.cli import main
from helijax.errors import HelijaxError


def test_nested_paths_set_typed_values_and_leave_the_rest():
    base = configs.tiny()
    new = overrides.apply(base, ["mpc.seeds=3", "fig6_hidden_units=[8, 16]", "relu_steps=250",
                                 "mpc.solver.learning_rate=2e-2", "sim_via=parts", "init_ablation_stable_fraction=1"])
    assert new.mpc.seeds == 3 and new.fig6_hidden_units == (8, 16) and new.relu_steps == 250
    assert new.mpc.solver.learning_rate == 0.02 and new.sim_via == "parts"
    assert isinstance(new.init_ablation_stable_fraction, float)  # a float field takes a whole number as a float
    assert new.mpc.tasks == base.mpc.tasks and new.deep == base.deep  # untouched groups are the same objects
    assert overrides.apply(base, []) is base
    assert overrides.apply(configs.fast_recipe(), ["work_budget=null"]).work_budget is None


@pytest.mark.parametrize("assignment,message", [
    ("mpc.sedes=3", "--set mpc.sedes: MpcConfig has no setting 'sedes' (it has "),
    ("mpc=3", "--set mpc: is a group of settings; set one of its fields (mpc.<field>)"),
    ("relu_hidden_units=1.5", "--set relu_hidden_units: expects a whole number, got '1.5'"),
    ("fig6_hidden_units=10", "--set fig6_hidden_units: expects a JSON list such as [1, 2], got '10'"),
    ("mpc.ideal=yes", "--set mpc.ideal: expects true or false, got 'yes'"),
    ("mpc.seeds=0", "config: mpc.seeds = 0: must be an integer ≥ 2"),
    ("seeds", "--set 'seeds': expected PATH=VALUE"),
    ("name.upper=x", "--set name.upper: 'upper' is below a str value, not a setting"),
])
def test_a_bad_path_or_value_is_one_error_naming_the_path(assignment, message):
    with pytest.raises(HelijaxError) as err:
        overrides.apply(configs.tiny(), [assignment])
    assert str(err.value).startswith(message), str(err.value)


def test_print_config_shows_the_tree_after_the_overrides(capsys):
    assert main(["reproduce", "--config", "paper", "--set", "mpc.seeds=2", "--print-config"]) == 0
    tree = json.loads(capsys.readouterr().out)
    assert tree["mpc"]["seeds"] == 2 and tree["name"] == "paper" and tree["protocol"]["horizon_s"] == 0.5
    assert main(["fit", "relu-net", "--learning-rate", "0.01", "--set", "retries=1", "--print-config"]) == 0
    recipe = json.loads(capsys.readouterr().out)
    assert (recipe["name"], recipe["learning_rate"], recipe["retries"]) == ("fast", 0.01, 1)
    assert main(["reproduce", "--config", "tiny", "--set", "nope=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--set nope: StudyConfig has no setting 'nope'" in err
    assert main(["fit", "mlp", "--data", "somewhere"]) == 2
    assert capsys.readouterr().err.strip() == "helijax fit: error: fit needs --out"


def test_overrides_name_the_report_and_no_overrides_keep_its_name():
    config = configs.tiny()
    plain = study.report_dir(config, 0, "fast", "toy", "out")
    tagged = study.report_dir(config, 0, "fast", "toy", "out", ("mpc.seeds=3",))
    assert plain == "out/toy-tiny-fast-seed0"
    assert tagged == f"out/toy-tiny-fast-seed0-set{overrides.digest(['mpc.seeds=3'])}" != plain
    assert overrides.digest(["a=1", "b=2"]) != overrides.digest(["b=2", "a=1"])  # later ones win: order matters
