"""The one cache rule for simulated data sets, shared by ``helijax simulate``, ``reproduce``, the sweeps and ``make``.

A simulated data set is a pure function of its preset, airframe, vehicle, pilot
and sensor parameters and its seed, so its directory name carries a hash of all
of them (:func:`helijax.sim.generate.preset_hash`, the ``config_hash`` the
simulator writes into the dataset's metadata): a change to the simulator gives a
new directory, never a stale one. ``make simulate`` writes exactly the directory
``make reproduce`` reads.

``via="stanford"`` takes the simulated flights the way real logs come: written in
the Stanford layout (``<dir>-stanford-logs``) and imported with the Stanford
importer (``<dir>-imported``), so the study exercises the whole import path.
"""

from __future__ import annotations

import json
import os

from helijax import outputs
from helijax.data import stanford, stanford_writer
from helijax.data.dataset import Parts, load_dataset, save_dataset
from helijax.sim.generate import preset_hash, simulate
from helijax.sim.presets import get_preset

DEFAULT_ROOT = "data"  # cache directory, relative to where helijax runs
DEFAULT_VEHICLE = "n9"  # the Stanford logs' airframe


def sim_dir(preset_name: str, seed: int, root: str = DEFAULT_ROOT, vehicle: str = DEFAULT_VEHICLE) -> str:
    """Where the simulator's ``preset_name`` with ``seed`` lives: ``ROOT/sim-<preset>[-<vehicle>]-seed<S>-<hash>``."""
    preset = get_preset(preset_name)
    tag = preset.name if vehicle == DEFAULT_VEHICLE else f"{preset.name}-{vehicle}"
    return os.path.join(root, f"sim-{tag}-seed{seed}-{preset_hash(preset, vehicle)[:10]}")


ROUTES = ("parts", "stanford")  # the simulator's own parts; those parts through the Stanford logs and importer


def route_dir(preset_name: str, seed: int, root: str = DEFAULT_ROOT, vehicle: str = DEFAULT_VEHICLE,
              via: str = "parts") -> str:
    """The dataset directory :func:`load_or_simulate` reads for ``via``: ``sim_dir`` itself, or its ``-imported``."""
    if via not in ROUTES:
        raise ValueError(f"unknown data route {via!r}")
    path = sim_dir(preset_name, seed, root, vehicle)
    return path if via == "parts" else path + "-imported"


def load_or_simulate(preset_name: str, seed: int, data_dir: str | None = None, root: str = DEFAULT_ROOT,
                     progress: bool = True, vehicle: str = DEFAULT_VEHICLE, via: str = "parts") -> tuple[Parts, str]:
    """``data_dir`` if given, else the simulator's preset from the cache (generated and saved once).

    ``via``: ``"parts"`` the simulator's own parts; ``"stanford"`` those parts
    written as Stanford logs and imported back (see the module docstring).
    """
    if data_dir:
        return load_dataset(data_dir), os.path.abspath(data_dir)
    target = route_dir(preset_name, seed, root, vehicle, via)
    if os.path.isfile(os.path.join(target, "dataset.json")):
        return load_dataset(target), target
    path = sim_dir(preset_name, seed, root, vehicle)
    if os.path.isfile(os.path.join(path, "dataset.json")):
        parts = load_dataset(path)
    else:
        parts = simulate(get_preset(preset_name), seed, progress=progress, vehicle=vehicle)
        save_dataset(parts, path)
    if via == "parts":
        return parts, path
    logs = path + "-stanford-logs"
    if outputs.kind_of(logs) != "logs":
        write_logs(parts, logs)
    stanford.import_to_dataset(logs, target, progress=progress)
    return load_dataset(target), target


def write_logs(parts: Parts, directory: str, overwrite: bool = False) -> str:
    """``parts`` as one Stanford-layout flight per part under ``directory`` (marked by ``logs.json``)."""
    with outputs.staged(directory, "logs", overwrite=overwrite) as tmp:
        flights = stanford_writer.write_stanford_dataset(parts, tmp)
        with open(os.path.join(tmp, outputs.MARKERS["logs"]), "w") as fh:
            json.dump({"layout": "stanford", "flights": [os.path.basename(f) for f in flights],
                       "source": dict(parts.meta)}, fh, indent=1, default=str)
    return directory
