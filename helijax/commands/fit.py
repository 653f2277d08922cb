"""`helijax fit MODEL --data DIR --out RUN`: fit a registry model and save it as a run (:mod:`helijax.runs`).

RUN gets ``model.json`` and ``params.npz``; a trained model also keeps its
resumable checkpoints in ``RUN/checkpoints``. RUN must not exist, be empty, or be
a helijax run: an existing run is replaced only with ``--overwrite`` (the new
one is trained in a temporary sibling and swapped in when complete) and
continued with ``--resume``. Every model flag says which models it applies to;
giving it for another model is an error.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile
import time

import jax

from helijax import configs, evaluation, models, outputs, runs, training
from helijax.commands.common import (
    add_config_flags,
    configured,
    nonnegative_float,
    nonnegative_int,
    positive_float,
    positive_int,
    prepare_data,
)
from helijax.errors import HelijaxError
from helijax.training import relu_budget

RELU = ("relu-net", "relu-net-ms")
MS = ("relu-net-ms",)
DEEP = ("relu-deep",)
MLP = ("mlp",)
CLOSED = models.CLOSED_FORM
TRAINED = RELU + DEEP + MLP


def layer_sizes(text: str) -> tuple[int, ...]:
    """argparse type: hidden layer sizes as comma-separated positive integers, e.g. ``256,256``."""
    try:
        sizes = tuple(int(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"layer sizes must be positive, got {text!r}")
    return sizes

# flag -> (dest, argparse kwargs, models it applies to, config field); the CLI's only model knowledge.
OPTIONS = {
    "--ridge": ("ridge", dict(type=nonnegative_float, help="ridge on unit-RMS columns, every component (0 = plain "
                              "least squares; default: chosen per component on the validation split)"), CLOSED,
                "ridge"),
    "--lag-horizon": ("lag_horizon", dict(type=nonnegative_float, help="use only the last S seconds of the "
                                          "window (default: --horizon)"), CLOSED[1:], "horizon_s"),
    "--recipe": ("relu_recipe", dict(choices=configs.RELU_RECIPES, help="training recipe (default fast; paper = "
                                     "Section V-B)"), RELU, None),
    "--hidden-units": ("relu_hidden_units", dict(type=positive_int, help="hidden units N per head (paper 2500)"),
                       RELU, "hidden_units"),
    "--base": ("relu_base", dict(choices=configs.RELU_BASES, help="the frozen base of Eq. 6: quadratic-lag (the "
                                 "paper); auto (per component, the closed-form model, plain or fitted under state "
                                 "noise, with the best validation score one step ahead and in free runs; fast's "
                                 "default); auto-one-step (per component, the best one step ahead: the ablation)"),
                RELU, "base"),
    "--init": ("relu_init", dict(choices=("exemplar", "gaussian"), help="initialisation (Section V-C)"), RELU,
               "init"),
    "--steps": ("relu_steps", dict(type=positive_int, help="optimiser steps (paper 200000, fast: planned within "
                                   "its work budget, at most 5000); the schedule keeps its shape; turns the plan "
                                   "off"), RELU, "steps"),
    "--work-budget": ("relu_work_budget", dict(type=positive_float, help="example-unit gradients per head "
                                               "(steps x batch x N) the plan may spend: N (down to a fifth of "
                                               "--hidden-units), the output weight decay and the steps are chosen "
                                               "on validation within it, from the data alone (fast: 1e9)"),
                      RELU, "work_budget"),
    "--budget-s": ("relu_budget_s", dict(type=positive_float, help="opt-in: plan within this many wall seconds "
                                         "for the whole fit instead of the work budget (the plan then depends on "
                                         "the machine and its load; --plan replays it)"), RELU, "budget_s"),
    "--plan": ("relu_plan", dict(metavar="RUN", help="replay the plan recorded by an earlier planned fit "
                                 "(RUN or RUN/model.json): its N, weight decay, steps, dtype and where its deadline "
                                 "stopped it; give the recipe flags that fit had"), RELU, None),
    "--learning-rate": ("relu_learning_rate", dict(type=positive_float, help="peak learning rate of the "
                                                   "mean-squared loss"), RELU, "learning_rate"),
    "--matmul-dtype": ("relu_matmul_dtype", dict(choices=configs.MATMUL_DTYPES, help="operand type of the step's "
                                                 "two big matmuls (paper: bfloat16, fast: float32)"), RELU,
                       "matmul_dtype"),
    "--checkpoint-every": ("checkpoint_every", dict(type=positive_int, help="steps between orbax checkpoints "
                                                   "(relu-deep checkpoints every chunk)"), RELU, None),
    "--deep-depth": ("deep_depth", dict(type=positive_int, help="hidden ReLU layers L ≥ 1 (the depth sweep's "
                                        "L = 0 linear head is not a relu-deep fit)"), DEEP, "depth"),
    "--deep-width": ("deep_width", dict(type=positive_int, help="units per hidden layer"), DEEP, "width"),
    "--deep-heads": ("deep_heads", dict(choices=configs.DEEP_HEADS, help="shared trunk or six heads"), DEEP, "heads"),
    "--deep-training": ("deep_training", dict(choices=configs.DEEP_TRAINING, help="block (QL frozen) or joint"),
                        DEEP, "training"),
    "--deep-base": ("deep_base", dict(choices=configs.RELU_BASES, help="the closed-form base under η: "
                                      "quadratic-lag (default) or, as relu-net's --base, auto / auto-one-step"),
                    DEEP, "base"),
    "--deep-steps": ("deep_steps", dict(type=positive_int, help="AdamW steps"), DEEP, "steps"),
    "--ms-curriculum": ("ms_curriculum", dict(type=layer_sizes, help="K_r of each fine-tune stage, samples per "
                                              "training rollout, e.g. 5,10,25"), MS, "multistep.curriculum"),
    "--ms-steps": ("ms_steps", dict(type=positive_int, help="Adam steps of each fine-tune stage"), MS,
                   "multistep.steps"),
    "--ms-batch-size": ("ms_batch_size", dict(type=positive_int, help="rollouts per fine-tune step"), MS,
                        "multistep.batch_size"),
    "--ms-learning-rate": ("ms_learning_rate", dict(type=positive_float, help="fine-tune Adam step size (η in "
                                                    "standardised units)"), MS, "multistep.learning_rate"),
    "--mlp-hidden": ("mlp_hidden", dict(type=layer_sizes, help="hidden layer sizes, e.g. 256,256"), MLP, "hidden"),
    "--mlp-steps": ("mlp_steps", dict(type=positive_int, help="AdamW steps at most (early stopping)"), MLP, "steps"),
    "--mlp-weight-decay": ("mlp_weight_decay", dict(type=nonnegative_float, help="decoupled weight decay"), MLP,
                           "weight_decay"),
    "--mlp-patience": ("mlp_patience", dict(type=positive_int, help="validations without a new best before "
                                            "stopping"), MLP, "patience"),
    "--mlp-state-noise": ("mlp_state_noise", dict(type=nonnegative_float, help="train on windows whose v, ω "
                                                  "carry Gaussian noise of this fraction of each channel's std "
                                                  "(0 = off)"), MLP, "state_noise"),
}


def register(sub):
    p = sub.add_parser("fit", help="fit a model to a data set",
                       description="Fit MODEL to a helijax dataset and save it as a loadable run.")
    p.add_argument("model", metavar="MODEL", help=f"one of: {', '.join(models.MODEL_NAMES)}")
    p.add_argument("--data", help="dataset directory (helijax format; required unless --print-config)")
    p.add_argument("--out", help="run directory to write (new, empty, or a run with --overwrite; required unless "
                   "--print-config)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run at --out")
    p.add_argument("--resume", action="store_true", help="continue the run checkpointed in OUT/checkpoints")
    proto = configs.PROTOCOL
    p.add_argument("--rate", type=positive_float, default=proto.rate_hz,
                   help=f"model sample rate, Hz (default {proto.rate_hz:g}, the paper's)")
    p.add_argument("--horizon", type=nonnegative_float, default=proto.horizon_s,
                   help=f"window horizon H, s (default {proto.horizon_s:g}, the paper's)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the split by part, and of fitting")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_flags(p, "the model's config", "learning_rate=1e-3 (or multistep.steps=200 for relu-net-ms)")
    group = p.add_argument_group("model options (each names the models it applies to)")
    for flag, (dest, kwargs, applies, _) in OPTIONS.items():
        kwargs = dict(kwargs, help=f"{', '.join(applies)}: {kwargs['help']}")
        group.add_argument(flag, dest=dest, default=None, **kwargs)
    p.set_defaults(run=run)


def given_options(args, model: str) -> dict:
    """Model flags given on the command line; one that does not apply to ``model`` is an error."""
    given = {flag: getattr(args, dest) for flag, (dest, _, _, _) in OPTIONS.items() if getattr(args, dest, None)
             is not None}
    wrong = [f for f in given if model not in OPTIONS[f][2]]
    if wrong:
        flag = wrong[0]
        raise HelijaxError(f"{flag} does not apply to {model} (it applies to {', '.join(OPTIONS[flag][2])})")
    if args.resume and model not in TRAINED:
        raise HelijaxError(f"--resume does not apply to {model} (closed-form models fit in one step)")
    return given


def config_from_args(model: str, args):
    """The model's configuration (:mod:`helijax.configs`) with the flags given on the command line."""
    models.get(model)
    given = given_options(args, model)
    fields = {OPTIONS[f][3]: v for f, v in given.items() if OPTIONS[f][3] is not None}
    ms_fields = {k.split(".", 1)[1]: fields.pop(k) for k in list(fields) if k.startswith("multistep.")}
    if model in CLOSED:
        return dataclasses.replace(configs.LinearConfig(), **fields).validate()
    if model in DEEP:
        return dataclasses.replace(configs.DeepConfig(), **fields).validate()
    if model in MLP:
        return dataclasses.replace(configs.MLPConfig(), **fields).validate()
    recipe = configs.relu_recipe(given.get("--recipe") or "fast")
    if "steps" in fields:
        # Keep the schedule's shape: halve at half the run, and check at least at the end.
        fields["decay_step"] = max(1, fields["steps"] // 2)
        fields["warmup_steps"] = min(recipe.warmup_steps, fields["steps"] // 10)
        # steps given: run them, unplanned (with --budget-s too: the most it may plan)
        fields.setdefault("budget_s", None)
        fields.setdefault("work_budget", None)
    every = given.get("--checkpoint-every")
    if every is not None:
        chunk = min(recipe.chunk, every)
        fields.update(checkpoint_every=every, chunk=chunk, eval_every=max(chunk, recipe.eval_every // chunk * chunk))
    recipe = configs.relu_recipe(recipe.name, **fields).validate()
    if model in MS:
        return configs.ReluMultistepRecipe(recipe, configs.relu_multistep(**ms_fields)).validate()
    return recipe


def _workdir(args) -> tuple[str, str | None]:
    """Where the run is written, and the temporary sibling to commit onto --out at the end (or None)."""
    out = os.path.abspath(args.out)
    if args.resume:
        if outputs.kind_of(out) != "run" or not os.path.isdir(os.path.join(out, "checkpoints")):
            raise HelijaxError(f"{out}: no checkpointed run to resume (expected {out}/checkpoints)")
        return out, None
    if (not args.overwrite and os.path.isfile(os.path.join(out, outputs.IN_PROGRESS_RUN))
            and not os.path.isfile(os.path.join(out, runs.MODEL_JSON))):
        raise HelijaxError(f"{out}: holds a run that was stopped before it finished (checkpoints, no model.json); "
                           "pass --resume to continue it, or --overwrite to start it again")
    if outputs.check_target(out, "run", overwrite=args.overwrite) == "new":
        outputs.make_dir(out)
        return out, None
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.tmp-", dir=os.path.dirname(out))
    outputs.make_dir(tmp)
    return tmp, tmp


def _holds_no_step(workdir: str) -> bool:
    """True when a run directory this fit created holds nothing but the checkpoint manager's own ``run.json``
    (and relu-net's plan, written before the first step)."""
    ckpt = os.path.join(workdir, "checkpoints")
    return set(os.listdir(workdir)) <= {"checkpoints"} and (not os.path.isdir(ckpt) or
                                                           set(os.listdir(ckpt)) <= {"run.json", relu_budget.PLAN_JSON})


def _warnings(prepared, config=None) -> list[str]:
    """What a user should know about the data before a fit: empty splits (with the real cause)."""
    out = []
    total = sum(s.parts.num_parts for s in prepared.splits.values())
    for name in ("val", "test"):
        split = prepared.splits[name]
        if split.parts.num_parts == 0:
            out.append(f"the {name} split is empty: it got 0 of the {total} parts (split "
                       f"{'/'.join(str(n) for n in prepared.split_sizes)} by part; more parts are needed)")
        elif split.num_examples == 0:
            out.append(f"the {name} split is empty: none of its {split.parts.num_parts} parts gives a window of "
                       f"{prepared.horizon_s:g} s")
    if getattr(config, "base", None) in ("auto", "auto-one-step") and prepared.splits["val"].num_examples == 0:
        flag = "--deep-base" if isinstance(config, configs.DeepConfig) else "--base"
        out.append(f"{flag} {config.base} chooses each component's base on the validation split, which is empty: "
                   "every component falls back to quadratic-lag")
    return out


OVERFIT_RATIO = 2.0  # validation RMS over training RMS above which a fit is reported as over-fitted


def generalisation(name: str, params, prepared) -> dict:
    """Train and validation RMS (overall and per component) and a warning when validation is much worse."""
    spec = models.get(name)
    out = {split: evaluation.evaluate_model(spec, params, prepared, split)["rms"]
           for split in ("train", "val") if prepared.splits[split].num_examples}
    if "val" in out and out["val"]["overall"] > OVERFIT_RATIO * out["train"]["overall"]:
        out["warning"] = (f"{name} may be over-fitted: validation RMS {out['val']['overall']:.4g} is "
                          f"{out['val']['overall'] / out['train']['overall']:.2g} times the training RMS "
                          f"{out['train']['overall']:.4g} (overall; fv_z {out['val']['fv_z']:.4g} vs "
                          f"{out['train']['fv_z']:.4g})")
    return out


def validation_curve(history: list) -> list[dict]:
    """Each validation of the run: step, seconds into training and the score per group (lower is better)."""
    return [{"step": h["step"], "elapsed_s": h.get("elapsed_s"), "val": h["val"]} for h in history if "val" in h]


def backoffs(history: list) -> list[dict]:
    """Each blow-up the run backed off from: the step it was rewound to, the new learning rate and why."""
    return [{"step": h["step"], **h["backoff"]} for h in history if "backoff" in h]


def validation_scores(name: str, params, prepared) -> dict | None:
    """The fitted model on the validation split, one step and in free runs (:data:`helijax.configs.ROLLOUT`)."""
    val = prepared.splits.get("val")
    if val is None or val.num_examples == 0:
        return None
    spec = models.get(name)
    entry = evaluation.evaluate_model(spec, params, prepared, "val")
    try:
        entry["rollout"] = evaluation.evaluate_model_rollouts(spec, params, prepared, "val")
    except HelijaxError as err:  # parts too short for the rollout horizon: the fit stands, without free-run scores
        print(f"helijax fit: warning: no validation rollouts ({err})", file=sys.stderr)
    return entry


def run(args):
    config = configured(config_from_args(args.model, args), args, rate_hz=args.rate)
    if args.print_config:
        return 0
    missing = [flag for flag in ("--data", "--out") if getattr(args, flag[2:]) is None]
    if missing:
        raise HelijaxError(f"fit needs {' and '.join(missing)}")
    plan = None if args.relu_plan is None else relu_budget.plan_of_run(args.relu_plan)
    existed = os.path.isdir(args.out)
    workdir, staged = _workdir(args)
    created = workdir if staged is None and not args.resume and not existed else None
    try:
        digest = runs.data_hash(args.data)
        prepared = prepare_data(args.data, args.rate, args.horizon, args.seed)
        warnings = _warnings(prepared, config)
        for w in warnings:
            print(f"helijax fit: warning: {w}", file=sys.stderr)
        ckpt = os.path.join(workdir, "checkpoints") if args.model in TRAINED else None
        t0 = time.perf_counter()
        params, report = training.fit(args.model, prepared, config, jax.random.PRNGKey(args.seed), checkpoint_dir=ckpt,
                                      resume=args.resume, progress=not args.quiet, plan=plan)
        seconds = time.perf_counter() - t0
        gap = generalisation(args.model, params, prepared)
        if gap.get("warning"):
            warnings.append(gap["warning"])
            print(f"helijax fit: warning: {gap['warning']}", file=sys.stderr)
        val_scores = validation_scores(args.model, params, prepared)
        fit = {"seconds": seconds, "n_train_examples": prepared.splits["train"].num_examples,
               "dropped_parts": prepared.dropped_parts, "best_val": report.best_val, "best_step": report.best_step,
               "resumed_from": report.resumed_from, "train_rms": gap.get("train"), "val_rms": gap.get("val"),
               "choice": report.choice, "val_curve": validation_curve(report.history),
               "backoffs": backoffs(report.history),
               "warnings": warnings, "val_rollout": (val_scores or {}).get("rollout")}
        runs.save_run(workdir, args.model, params, prepared, config=report.config,
                      data={"path": os.path.abspath(args.data), "sha256": digest}, fit=fit)
        if staged is not None:
            outputs.commit(staged, os.path.abspath(args.out), "run", overwrite=True)
    except BaseException:
        if staged is not None:
            shutil.rmtree(staged, ignore_errors=True)
        elif created is not None and _holds_no_step(created):
            shutil.rmtree(created)  # only our own run.json: nothing to resume, and the user's rerun is not refused
        raise
    print(f"fitted {args.model} on {fit['n_train_examples']} examples -> {args.out}")
    if val_scores:
        print(f"validation: {evaluation.score_line(val_scores)}")
    return 0
