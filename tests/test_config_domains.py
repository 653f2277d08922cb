"""Every setting's domain, checked over the whole config tree before any work: one line per bad value naming
its path, the value and the domain; the presets pass; the CLI refuses with exit 2 and leaves nothing behind."""

import dataclasses
import json
import typing

import pytest

from helijax import config_domains, configs, models, overrides
from helijax.cli import main
from helijax.config_domains import ConfigError
from helijax.sim import maneuvers, params, presets

# (--set assignment on the tiny study, the one line it gives)
BAD = [
    ("fig6_hidden_units=[]", "fig6_hidden_units = []: must be a non-empty list of positive integers"),
    ("fig6_hidden_units=[10, 0]", "fig6_hidden_units = [10, 0]: must be a non-empty list of positive integers"),
    ("rollout.horizon_s=-1", "rollout.horizon_s = -1.0: must be a positive multiple of 1/rate_hz (0.02 s)"),
    ("rollout.horizon_s=0.013", "rollout.horizon_s = 0.013: must be a positive multiple of 1/rate_hz (0.02 s)"),
    ("rollout.start_stride_s=0",
     "rollout.start_stride_s = 0.0: must be null or a positive multiple of 1/rate_hz (0.02 s)"),
    ("rollout.report_horizons_s=[0.5, 3]",
     "rollout.report_horizons_s = [0.5, 3]: must each be at most horizon_s (1 s)"),
    ("rollout.envelope_margin=[1]", "rollout.envelope_margin = [1]: must be a list of 2 finite numbers ≥ 0"),
    ("rollout.envelope_multiple=0.5", "rollout.envelope_multiple = 0.5: must be a number in [1, inf)"),
    ("protocol.rate_hz=0", "protocol.rate_hz = 0.0: must be a finite number > 0"),
    ("protocol.horizon_s=0.51", "protocol.horizon_s = 0.51: must be a non-negative multiple of 1/rate_hz (0.02 s)"),
    ("protocol.split=[0, 1, 1]", "protocol.split = [0, 1, 1]: must give the training split at least one part"),
    ("protocol.split=[1, 2]", "protocol.split = [1, 2]: must be a list of 3 integers ≥ 0"),
    ("protocol.horizon_s=20", "protocol.horizon_s = 20.0: must be shorter than part_s (10 s)"),
    ("linear.horizon_s=1.0", "linear.horizon_s = 1.0: must be at most protocol.horizon_s (0.5 s)"),
    ("linear.ridge=-1", "linear.ridge = -1.0: must be null or a finite number ≥ 0"),
    ("linear.ridge_grid=[]", "linear.ridge_grid = []: must be a non-empty list of finite numbers ≥ 0"),
    ("relu_recipe=fastx", 'relu_recipe = "fastx": must be one of paper, fast, tiny'),
    ("relu_hidden_units=0", "relu_hidden_units = 0: must be a positive integer"),
    ("relu_steps=0", "relu_steps = 0: must be null or a positive integer"),
    ("init_ablation_stable_fraction=0", "init_ablation_stable_fraction = 0.0: must be a number in (0, 1]"),
    ("init_ablation_backoff=1", "init_ablation_backoff = 1.0: must be a number in (0, 1)"),
    ("history_ablation_steps=-5", "history_ablation_steps = -5: must be a positive integer"),
    ("fig3_parts=0", "fig3_parts = 0: must be a positive integer"),
    ("fig6_steps=0", "fig6_steps = 0: must be null or a positive integer"),
    ("sweep_horizon_s=[0.01]",
     "sweep_horizon_s = [0.01]: must be a non-empty list of non-negative multiples of 1/rate_hz (0.02 s)"),
    ("sim_preset=huge", 'sim_preset = "huge": must be one of tiny, paper, paper-4x, tiny-exact, paper-exact, '
                        'paper-4x-exact'),
    ("sim_vehicle=cessna", 'sim_vehicle = "cessna": must be one of n9, rmax, 450'),
    ("sim_via=email", 'sim_via = "email": must be one of stanford, parts'),
    ("name=", 'name = "": must be a non-empty string'),
    ("deep.heads=seven", 'deep.heads = "seven": must be one of shared, six'),
    ("deep.depth=-1", "deep.depth = -1: must be an integer ≥ 0"),
    ("deep.warmup_steps=400", "deep.warmup_steps = 400: must be below steps (300)"),
    ("mlp.hidden=[]", "mlp.hidden = []: must be a non-empty list of positive integers"),
    ("mlp.state_noise=-0.1", "mlp.state_noise = -0.1: must be a finite number ≥ 0"),
    ("multistep.training=both", 'multistep.training = "both": must be one of block, joint'),
    ("multistep.val_horizons_s=[0.5, 0.011]", "multistep.val_horizons_s = [0.5, 0.011]: must be a non-empty list of "
                                              "positive multiples of 1/rate_hz (0.02 s)"),
    ("relu_multistep.curriculum=[5, 0]", "relu_multistep.curriculum = [5, 0]: must be a list of positive integers"),
    ("depth_sweep.depths=[]", "depth_sweep.depths = []: must be a non-empty list of integers ≥ 0"),
    ("depth_sweep.rollout_stride_s=0.003",
     "depth_sweep.rollout_stride_s = 0.003: must be a positive multiple of 1/rate_hz (0.02 s)"),
    ('generality.lines=[["a", "cessna", 1.0]]', 'generality.lines = [["a", "cessna", 1.0]]: must be a non-empty list '
     "of [label, airframe, fraction] lines (airframe one of n9, rmax, 450, fraction in (0, 1])"),
    ("mpc.seeds=1", "mpc.seeds = 1: must be an integer ≥ 2"),
    ("mpc.tasks=[]", "mpc.tasks = []: must be a non-empty list"),
    ('mpc.baselines=["hover-stick"]', 'mpc.baselines = ["hover-stick"]: must be a list of names from zero-stick, '
                                      "trim-stick"),
    ("mpc.confidence=1", "mpc.confidence = 1.0: must be a number in (0, 1)"),
    ("mpc.guard.rate_quantile=0", "mpc.guard.rate_quantile = 0.0: must be a number in (0, 1]"),
    ("mpc.guard.sticks=wide", 'mpc.guard.sticks = "wide": must be one of box, data'),
    ("mpc.solver.replan_hz=7", "mpc.solver.replan_hz = 7.0: must be a rate in Hz that divides rate_hz (50 Hz)"),
    ("mpc.solver.horizon_s=0.71", "mpc.solver.horizon_s = 0.71: must be a positive multiple of 1/rate_hz (0.02 s)"),
    ("mpc.solver.beta2=1", "mpc.solver.beta2 = 1.0: must be a number in [0, 1)"),
    ("mpc.cost.position_m=0", "mpc.cost.position_m = 0.0: must be a finite number > 0"),
    ("mpc.envelope.rotor_speed_range=[1.3, 0.6]",
     "mpc.envelope.rotor_speed_range = [1.3, 0.6]: must be a pair [lo, hi] of finite numbers > 0 with lo < hi"),
    ("mpc.relu_compress.ranks=[0]", "mpc.relu_compress.ranks = [0]: must be a non-empty list of positive integers"),
    ("mpc_full.warmup_s=-1", "mpc_full.warmup_s = -1.0: must be a finite number ≥ 0"),
]


@pytest.mark.parametrize("assignment,line", BAD, ids=[a for a, _ in BAD])
def test_each_bad_value_is_its_one_line(assignment, line):
    with pytest.raises(ConfigError) as err:
        overrides.apply(configs.tiny(), [assignment])
    assert err.value.lines == [f"config: {line}"]


LINE = dict(BAD)


@pytest.mark.parametrize("assignment", ["fig6_hidden_units=[]", "rollout.horizon_s=-1", "mpc.solver.replan_hz=7"])
def test_reproduce_refuses_before_any_work(assignment, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["reproduce", "--config", "tiny", "--out", str(tmp_path / "reports"), "--cache", str(tmp_path / "data"),
            "--quiet", "--set", assignment]
    assert main(argv) == 2
    assert capsys.readouterr().err == f"helijax reproduce: error: config: {LINE[assignment]}\n"
    assert list(tmp_path.iterdir()) == []  # no data cache, no report directory, nothing else


def test_every_bad_value_gets_its_line_in_field_order(capsys):
    assert main(["reproduce", "--config", "tiny", "--set", "rollout.horizon_s=-1", "--set", "fig6_hidden_units=[]",
                 "--print-config"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"helijax reproduce: error: config: {LINE['fig6_hidden_units=[]']}",
        f"helijax reproduce: error: config: {LINE['rollout.horizon_s=-1']}"]


def test_settings_that_constrain_each_other_may_be_set_in_either_order():
    both = ["rollout.horizon_s=0.4", "rollout.report_horizons_s=[0.2, 0.4]"]
    for order in (both, both[::-1]):
        assert overrides.apply(configs.tiny(), order).rollout.report_horizons_s == (0.2, 0.4)


@pytest.mark.parametrize("name", sorted(configs.CONFIGS))
def test_every_preset_validates(name):
    config = configs.get(name)
    assert config_domains.problems(config, config.protocol.rate_hz) == []
    for recipe in ("paper", "fast", "tiny"):
        config.recipe(recipe)  # each recipe the study can build from it
    config.recipe("paper", hidden_units=config.init_ablation_hidden_units, steps=config.init_ablation_steps)


@pytest.mark.parametrize("make", [configs.paper_recipe, configs.fast_recipe, configs.tiny_recipe, configs.DeepConfig,
                                  configs.tiny_deep, configs.MLPConfig, configs.tiny_mlp, configs.MultistepConfig,
                                  configs.relu_multistep, configs.ReluMultistepRecipe, configs.LinearConfig,
                                  configs.MpcConfig, configs.tiny_mpc, lambda: configs.full_mpc(configs.MpcConfig()),
                                  configs.RolloutConfig])
def test_every_model_and_mpc_default_validates(make):
    config = make()
    assert config.validate() is config


def _config_classes(cls, seen):
    """Every config dataclass reachable from ``cls`` through its field annotations."""
    if cls in seen:
        return seen
    seen.add(cls)
    for hint in typing.get_type_hints(cls).values():
        for arg in (hint, *typing.get_args(hint), *(a for t in typing.get_args(hint) for a in typing.get_args(t))):
            if dataclasses.is_dataclass(arg):
                _config_classes(arg, seen)
    return seen


CLASSES = sorted(_config_classes(configs.StudyConfig, set()) | _config_classes(configs.ReluMultistepRecipe, set()),
                 key=lambda c: c.__name__)


@pytest.mark.parametrize("cls", CLASSES, ids=[c.__name__ for c in CLASSES])
def test_every_field_declares_its_domain_or_is_a_group(cls):
    """A new setting without a domain is caught here (a group of settings is checked through its own fields)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        group = any(dataclasses.is_dataclass(a) for a in (hints[f.name], *typing.get_args(hints[f.name])))
        assert group or "domain" in f.metadata, f"{cls.__name__}.{f.name} declares no domain"


def test_a_bad_value_inside_a_list_of_groups_names_its_index():
    bad = dataclasses.replace(configs.MPC_FLIPS, seconds=0.005, prm_ranges=((40, 0.0, 0.5),))
    study = dataclasses.replace(configs.tiny(), mpc=dataclasses.replace(configs.tiny_mpc(), tasks=(bad,)))
    assert config_domains.problems(study, 50.0) == [
        "config: mpc.tasks[0].seconds = 0.005: must be a positive multiple of 1/rate_hz (0.02 s)",
        "config: mpc.tasks[0].prm_ranges = [[40, 0.0, 0.5]]: must be a list of [index, lo, hi] ranges with "
        "0 ≤ index < the family's uniforms and 0 ≤ lo ≤ hi ≤ 1"]
    two = dataclasses.replace(configs.MpcConfig(), tasks=(configs.MPC_FLIPS, configs.MPC_FLIPS))
    assert config_domains.problems(two, 50.0) == [
        f"config: tasks = {config_domains.shown(two.tasks)}: must have distinct names (got flips, flips)"]


def test_durations_are_checked_at_the_trees_rate():
    slow = overrides.apply(configs.tiny(), ["protocol.rate_hz=10", "rollout.report_horizons_s=[0.5, 1.0]",
                                            "rollout.curve_every_s=0.1", "protocol.horizon_s=0.5",
                                            "mpc.solver.replan_hz=10", "mpc_full.solver.replan_hz=10"])
    assert slow.protocol.rate_hz == 10.0
    with pytest.raises(ConfigError, match=r"^config: rollout.horizon_s = 1.05: must be a positive multiple of "
                                          r"1/rate_hz \(0.1 s\)$"):
        overrides.apply(slow, ["rollout.horizon_s=1.05"])
    recipe = configs.fast_recipe()
    assert recipe.validate(rate_hz=40.0) is recipe
    with pytest.raises(ConfigError, match=r"base_choice.start_stride_s = 0.01: .* \(0.025 s\)"):
        overrides.apply(recipe, ["base_choice.start_stride_s=0.01"], rate_hz=40.0)
    # the library checks a model's config before it knows the data's rate: there a duration need only be positive
    quarter = configs.MultistepConfig(val_start_stride_s=0.125)
    assert quarter.validate() is quarter and quarter.validate(rate_hz=40.0) is quarter
    with pytest.raises(ConfigError, match=r"^config: val_start_stride_s = 0.125: must be null or a positive multiple"):
        quarter.validate(rate_hz=50.0)
    with pytest.raises(ConfigError, match=r"^config: val_start_stride_s = -1.0: must be null or positive seconds$"):
        configs.MultistepConfig(val_start_stride_s=-1.0).validate()


def test_fit_and_mpc_take_the_same_set_and_print_config(tmp_path, capsys):
    assert main(["mpc", "--config", "tiny", "--set", "seeds=3", "--set", "solver.iterations=4", "--print-config"]) == 0
    tree = json.loads(capsys.readouterr().out)
    assert (tree["seeds"], tree["solver"]["iterations"], tree["tasks"][0]["name"]) == (3, 4, "hover")
    assert main(["mpc", "--config", "tiny", "--seeds", "5", "--set", "seeds=6", "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["seeds"] == 6  # --set after the flags
    out = tmp_path / "mpc"
    assert main(["mpc", "somewhere", "--config", "tiny", "--out", str(out), "--set", "solver.replan_hz=7"]) == 2
    assert capsys.readouterr().err == ("helijax mpc: error: config: solver.replan_hz = 7.0: must be a rate in Hz "
                                       "that divides rate_hz (50 Hz)\n")
    assert not out.exists()
    assert main(["mpc", "--config", "tiny"]) == 2
    assert capsys.readouterr().err == "helijax mpc: error: mpc needs at least one RUN\n"
    run = tmp_path / "run"
    assert main(["fit", "relu-net", "--data", str(tmp_path / "nodata"), "--out", str(run), "--set",
                 "learning_rate=-1"]) == 2
    assert capsys.readouterr().err == "helijax fit: error: config: learning_rate = -1.0: must be a finite number > 0\n"
    assert not run.exists()
    assert main(["fit", "relu-net", "--rate", "40", "--set", "base_choice.start_stride_s=0.01", "--print-config"]) == 2
    assert "(0.025 s)" in capsys.readouterr().err


def test_the_names_configs_checks_are_the_tables_that_hold_them():
    assert configs.SIM_AIRFRAMES == tuple(params.AIRFRAMES)
    assert configs.SIM_PRESETS == tuple(presets.PRESETS)
    assert configs.MANEUVER_FAMILIES == maneuvers.NAMES and configs.MANEUVER_UNIFORMS == maneuvers.NUM_PRM
    assert configs.MODEL_NAMES == models.MODEL_NAMES


def test_domains_read_as_written():
    d = config_domains.interval("(0, 1]")
    assert [d.holds(v, 50.0) for v in (0.0, 1e-9, 1.0, 1.5, float("nan"), True, "1")] == [
        False, True, True, False, False, False, False]
    s = config_domains.samples(positive=False)
    assert [s.holds(v, 50.0) for v in (0.0, 0.02, 0.5, 0.51, -0.02)] == [True, True, True, False, False]
    assert config_domains.POSITIVE_INT.holds(3, 50.0) and not config_domains.POSITIVE_INT.holds(3.0, 50.0)
    assert not config_domains.list_of(config_domains.POSITIVE_INT).holds([1, 2], 50.0)  # a tuple, as --set stores
    assert config_domains.shown((1, None, "a", 0.5)) == '[1, null, "a", 0.5]'
