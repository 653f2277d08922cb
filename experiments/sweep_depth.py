"""`make sweep-depth`: relu-deep depth, head layout, training criterion — one-step and rollout error (issue 8).

Every point is fitted on the same prepared data (same split seed) and scored on
the test split two ways: the paper's one-step RMS of f (Eq. 2) and the rollout
block of :mod:`helijax.rollout` (RMS of v, ω, attitude, position at 0.5/1/2 s).
Writes ``OUT/sweep_depth-<config>-<seed>/sweep_depth.json`` and two PNGs.

    python -m experiments.sweep_depth --config tiny|paper [--data DIR] [--seed S] [--out reports]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import numpy as np

from helijax import features, multistep, rollout
from helijax.data import pipeline
from helijax.data.dataset import load_dataset
from helijax.models import deep, linear, predict_split


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """The declared grid. Points: QL; depth sweep (shared, block); heads and training at ``compare_depth``;
    K-step fine-tunes of the ``compare_depth`` shared/block model."""

    name: str
    sim_preset: str  # simulator preset used when no --data is given
    rate_hz: float = 50.0  # Hz, model rate (Section V-D)
    horizon_s: float = 0.5  # s, history H (Section V-D)
    depths: tuple[int, ...] = (0, 1, 2, 3)  # hidden ReLU layers L swept (shared trunk, block training)
    width: int = 256  # units per hidden layer M
    steps: int = 6000  # Adam steps per one-step fit
    batch_size: int = 256  # examples per Adam step
    compare_depth: int = 2  # L at which six-heads vs shared and joint vs block are compared
    multistep_steps: tuple[int, ...] = (10, 25)  # K_r samples per training rollout (0.2 s, 0.5 s at 50 Hz)
    multistep_state_weight: float = 0.0  # λ of the K-step loss
    multistep_train_steps: int = 1500  # Adam steps of each fine-tune
    rollout_stride_s: float = 2.0  # s between rollout starts in a test part


PAPER = SweepConfig(name="paper", sim_preset="paper")
TINY = SweepConfig(name="tiny", sim_preset="tiny", depths=(0, 2), width=32, steps=200, batch_size=64,
                   multistep_steps=(10,), multistep_train_steps=60)
CONFIGS = {c.name: c for c in (PAPER, TINY)}


def load_parts(config: SweepConfig, data: str | None, seed: int):
    """Imported or cached data if given/present, else the simulator preset (generated now)."""
    cached = os.path.join("data", f"sim-{config.sim_preset}-{seed}")
    for path in (data, cached):
        if path and os.path.isdir(path):
            return load_dataset(path), path
    from helijax.sim import simulate

    return simulate(config.sim_preset, seed=seed), f"simulator preset '{config.sim_preset}', seed {seed}"


def points(config: SweepConfig):
    """``(name, DeepConfig, fine-tune MultistepConfig | None)`` for every grid point, in report order."""
    base = deep.DeepConfig(width=config.width, steps=config.steps, batch_size=config.batch_size,
                           chunk_steps=max(config.steps // 10, 1))
    out = [(f"deep-L{L}", dataclasses.replace(base, depth=L), None) for L in config.depths]
    at = dataclasses.replace(base, depth=config.compare_depth)
    out.append((f"deep-L{config.compare_depth}-six", dataclasses.replace(at, heads="six"), None))
    out.append((f"deep-L{config.compare_depth}-joint", dataclasses.replace(at, training="joint"), None))
    for k in config.multistep_steps:
        ms = multistep.MultistepConfig(rollout_steps=k, state_weight=config.multistep_state_weight,
                                       steps=config.multistep_train_steps,
                                       chunk_steps=max(config.multistep_train_steps // 6, 1))
        out.append((f"deep-L{config.compare_depth}-ms{k}", at, ms))
    return out


def score(name, fn, params, prepared, rcfg, fit_s, extra=None):
    """One-step test RMS per component and overall, plus the rollout block."""
    test = prepared.splits["test"]
    rms = deep.one_step_rms(params, test) if fn is deep.predict_window else _one_step(fn, params, test)
    ro = rollout.rollout_metrics(rollout.rollout_parts(fn, params, test, rcfg), prepared.maneuver_names, rcfg)
    row = {"name": name, "fit_s": fit_s, "one_step_rms": [float(r) for r in rms],
           "one_step_rms_all": float(np.sqrt(np.mean(np.square(rms)))), "rollout": ro}
    row.update(extra or {})
    h = ro["horizons"]
    print(f"[sweep-depth] {name:18s} 1-step {row['one_step_rms_all']:.3f} | v@2s {h['2']['v']} "
          f"att@2s {h['2']['attitude']} div {ro['divergence']['count']} | fit {fit_s:.0f} s", flush=True)
    return row


def _one_step(fn, params, split):
    f = np.asarray(features.at_index(split.f, split.index))
    return np.sqrt(np.mean((f - predict_split(fn, params, split)) ** 2, axis=0))


def run(config: SweepConfig, data: str | None, seed: int, out_dir: str) -> dict:
    parts, source = load_parts(config, data, seed)
    prepared = pipeline.prepare(parts, rate_hz=config.rate_hz, horizon_s=config.horizon_s, seed=seed)
    rcfg = rollout.RolloutConfig(start_stride_s=config.rollout_stride_s)
    t0 = time.perf_counter()
    base = linear.fit(prepared, model="quadratic-lag")
    rows = [score("quadratic-lag", linear.predict_window, base, prepared, rcfg, time.perf_counter() - t0)]
    floor = rollout.rollout_metrics(rollout.replay_observed(prepared.splits["test"], rcfg), prepared.maneuver_names,
                                    rcfg)
    fitted = {}
    key = jax.random.PRNGKey(seed)
    for name, dcfg, ms in points(config):
        key, k = jax.random.split(key)
        t0 = time.perf_counter()
        if ms is None:
            params = deep.fit(prepared, dcfg, k, base=base)
            extra = {"depth": dcfg.depth, "width": dcfg.width, "heads": dcfg.heads, "training": dcfg.training,
                     "num_params": deep.num_params(params)}
            fitted[(dcfg.depth, dcfg.heads, dcfg.training)] = params
        else:
            params = multistep.fine_tune(fitted[(dcfg.depth, "shared", "block")], prepared, ms, k)
            extra = {"depth": dcfg.depth, "width": dcfg.width, "heads": dcfg.heads, "training": "block",
                     "fine_tune": dataclasses.asdict(ms)}
        rows.append(score(name, deep.predict_window, params, prepared, rcfg, time.perf_counter() - t0, extra))
    result = {"config": dataclasses.asdict(config), "seed": seed, "data": source, "rows": rows,
              "observed_f_replay": floor,
              "rollout_config": {"horizon_s": rcfg.horizon_s, "start_stride_s": rcfg.start_stride_s,
                                 "envelope": dataclasses.asdict(rcfg.envelope)},
              "num_test_parts": int(prepared.splits["test"].parts.num_parts)}
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "sweep_depth.json"), "w") as fh:
        json.dump(result, fh, indent=1, allow_nan=False)
    plot(result, out_dir)
    return result


def plot(result: dict, out_dir: str) -> None:
    """``sweep_depth.png`` (one-step and 2 s rollout error against depth) and ``sweep_depth_rollout.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    depth_rows = [r for r in rows if "depth" in r and r["heads"] == "shared" and r["training"] == "block"
                  and "fine_tune" not in r]
    ql = rows[0]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    L = [r["depth"] for r in depth_rows]
    axes[0].plot(L, [r["one_step_rms_all"] for r in depth_rows], "o-", label="relu-deep (shared, block)")
    axes[0].axhline(ql["one_step_rms_all"], color="k", ls="--", label="quadratic-lag")
    axes[0].set_ylabel("one-step test RMS of f (all 6)")
    v2 = [r["rollout"]["horizons"]["2"]["v"] for r in depth_rows]
    axes[1].plot(L, [np.nan if v is None else v for v in v2], "o-", label="relu-deep (shared, block)")
    if ql["rollout"]["horizons"]["2"]["v"] is not None:
        axes[1].axhline(ql["rollout"]["horizons"]["2"]["v"], color="k", ls="--", label="quadratic-lag")
    axes[1].set_ylabel("rollout RMS v error at 2 s [m/s]")
    for ax in axes:
        ax.set_xlabel("hidden layers L")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "sweep_depth.png"), dpi=120)
    plt.close(fig)
    curves = {r["name"]: r["rollout"] for r in rows}
    if "observed_f_replay" in result:
        curves["logged f replay (reference)"] = result["observed_f_replay"]
    rollout.plot_error_curves(curves, os.path.join(out_dir, "sweep_depth_rollout.png"),
                              title="test rollouts: RMS error against horizon")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="paper", choices=sorted(CONFIGS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", default=None, help="dataset directory (default: the simulator preset)")
    parser.add_argument("--out", default="reports")
    args = parser.parse_args(argv)
    out_dir = os.path.join(args.out, f"sweep_depth-{args.config}-{args.seed}")
    run(CONFIGS[args.config], args.data, args.seed, out_dir)
    print(f"[sweep-depth] wrote {out_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
