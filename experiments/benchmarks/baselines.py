"""Fit time and peak memory of each closed-form baseline on a paper-size training set.

The paper's training set has 302 546 examples at H = 0.5 s, 50 Hz; each
baseline took about 10 minutes. Here the toy vehicle (helijax.data.toy) gives
700 parts of 10 s at 50 Hz, split 90/5/5 by part: ≈ 300 000 training examples.
Target: every fit under 30 s on the 2-core machine.

Each model is fitted in its own worker process so that its peak RSS is its
own (data + fit), not the high-water mark of earlier models.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc

from helijax.configs import PROTOCOL
from helijax.models import CLOSED_FORM as MODELS

PAPER = {"num_parts": 700, "part_s": PROTOCOL.part_s, "repeats": 3}  # ≈ 300 000 train examples
QUICK = {"num_parts": 40, "part_s": PROTOCOL.part_s, "repeats": 1}
RATE_HZ = PROTOCOL.rate_hz  # the paper's model rate; the toy is generated at it (no resampling)
HORIZON_S = PROTOCOL.horizon_s  # the paper's H
SIZES = (90, 5, 5)  # train / val / test proportions by part


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


def worker(model: str, data_dir: str, repeats: int) -> dict:
    """Load, prepare, fit ``repeats`` times; time each fit, record memory."""
    from helijax import training
    from helijax.data import pipeline
    from helijax.data.dataset import load_dataset

    prepared = pipeline.prepare(load_dataset(data_dir), RATE_HZ, HORIZON_S, seed=0, sizes=SIZES)
    rss_before = _rss_mb()
    times, params = [], None
    for r in range(repeats):
        if r == repeats - 1:
            tracemalloc.start()  # numpy-side allocations of one fit (XLA buffers are not traced)
        t0 = time.perf_counter()
        params, _ = training.fit(model, pipeline.without_fits(prepared))  # each repeat fits anew
        times.append(time.perf_counter() - t0)
    numpy_peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    info = params.info_dict()
    return {
        "fit_s": times,
        "fit_s_median": statistics.median(times),
        "first_fit_s (incl. jit compile)": times[0],
        "peak_rss_mb (data + fit)": _rss_mb(),
        "rss_before_fit_mb": rss_before,
        "tracemalloc_peak_mb (one fit, numpy)": numpy_peak,
        "n_train_examples": info["n_examples"],
        "design_columns": info["columns"],
        "rank": info["rank"],
        "solver": info["solver"],
    }


def _make_data(directory: str, num_parts: int, part_s: float) -> float:
    from helijax.data.dataset import save_dataset
    from helijax.data.toy import make_toy_parts

    t0 = time.perf_counter()
    save_dataset(make_toy_parts(seed=0, num_parts=num_parts, part_s=part_s, rate_hz=RATE_HZ), directory)
    return time.perf_counter() - t0


def run(quick: bool) -> dict:
    size = QUICK if quick else PAPER
    out = {"models": {}, "num_parts": size["num_parts"], "part_s": size["part_s"], "rate_hz": RATE_HZ,
           "horizon_s": HORIZON_S, "target_fit_s": 30.0}
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = os.path.join(tmp, "data")
        out["data_generation_s"] = _make_data(data_dir, size["num_parts"], size["part_s"])
        for model in MODELS:
            cmd = [sys.executable, "-m", "experiments.benchmarks.baselines", model, data_dir, str(size["repeats"])]
            res = subprocess.run(cmd, capture_output=True, text=True, check=True)
            out["models"][model] = json.loads(res.stdout.strip().splitlines()[-1])
    out["all_under_target"] = all(m["fit_s_median"] < out["target_fit_s"] for m in out["models"].values())
    return out


if __name__ == "__main__":
    print(json.dumps(worker(sys.argv[1], sys.argv[2], int(sys.argv[3]))))
