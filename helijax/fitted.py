"""A fitted model as one object you can step inside a simulator, a planner or a controller.

    model = helijax.load_model("reports/<run>/runs/relu-net")
    window = model.window(v_Wx3, w_Wx3, u_WxC)          # the last W logged samples
    states_Tx13 = model.rollout(state13, window, u_TxC)  # Eq. 1 with the model's f, T samples ahead

:class:`Model` is a frozen pytree dataclass: its parameters are the pytree's
leaves, everything else is static. ``predict``, ``step`` and ``rollout`` are
pure, so they compose with ``jax.jit`` and ``jax.vmap`` and differentiate with
respect to the controls and the parameters. ``step`` is exactly the integrator
the rollout evaluation uses (:func:`helijax.models.stepping.step`).

:func:`export` writes ``predict`` and ``step`` with ``jax.export`` (a symbolic
batch dimension, parameters baked in) into one file; :func:`load_exported` runs
that file without helijax's model code.

Axis legend: W window rows (K + 1), F = 7 + 2 C features per row, C controls, T samples, B batch.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
import zlib
from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax import export as jax_export

from helijax import features, outputs, runs
from helijax.configs import ReluCompressConfig
from helijax.errors import HelijaxError
from helijax.models import relu_compress, stepping

EXPORT_FORMAT = 1


@dataclasses.dataclass(frozen=True)
class Model:
    """A fitted dynamics model: f from a window of past samples, and Eq. 1 stepped with it."""

    params: Any  # the model's parameters (the only pytree leaves)
    name: str  # registry name, e.g. "relu-net"
    rate_hz: float  # Hz, the sample rate it was fitted at (one step = 1 / rate_hz)
    window_len: int  # W = K + 1 samples of history it reads
    controls: tuple[str, ...]  # names of the control channels, in the order of u
    predict_window: Callable  # the registry's (params, win [E, W, F]) -> f [E, 6]

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def num_controls(self) -> int:
        return len(self.controls)

    def predict(self, window):
        """f of the model (Eq. 3–8): ``[W, F] -> [6]`` or ``[E, W, F] -> [E, 6]``."""
        window = jnp.asarray(window)
        if window.ndim == 2:
            return self.predict_window(self.params, window[None])[0]
        return self.predict_window(self.params, window)

    def control_row(self, window_WxF, u_C):
        """``y = [u u̇]`` of a new sample: u̇ is the backward difference to the window's newest u (causal)."""
        u_prev = window_WxF[-1, features.X_SIZE : features.X_SIZE + self.num_controls]
        return jnp.concatenate([u_C, (u_C - u_prev) / self.dt])

    def step(self, state, window, u):
        """One sample of Eq. 1 with the model's f: ``(s [13], window [W, F], u [C]) -> (s', window')``."""
        s_next, win_next, _ = stepping.step(self.predict_window, self.params, state, window,
                                            self.control_row(window, u), self.dt)
        return s_next, win_next

    def rollout(self, state, window, u_TxC):
        """``T`` steps under the controls ``u_TxC``: ``-> states [T, 13]`` (the state after each control)."""

        def body(carry, u):
            s, win = self.step(*carry, u)
            return (s, win), s

        _, states = jax.lax.scan(body, (jnp.asarray(state), jnp.asarray(window)), jnp.asarray(u_TxC))
        return states

    def window(self, v_Wx3, w_Wx3, u_WxC):
        """The window of the last W logged samples (oldest first), as the model reads it.

        Give W + 1 samples and the oldest is used only for the first u̇; with W
        samples the oldest row's u̇ is 0 (no earlier control to difference).
        """
        v, w, u = (jnp.asarray(a, jnp.float32) for a in (v_Wx3, w_Wx3, u_WxC))
        if u.shape[-1] != self.num_controls:
            raise HelijaxError(f"{self.name} takes {self.num_controls} controls {self.controls}, got {u.shape[-1]}")
        rows = features.sample_features(v, w, u, self.dt)
        if rows.shape[0] < self.window_len:
            raise HelijaxError(f"{self.name} needs {self.window_len} samples of history, got {rows.shape[0]}")
        return rows[-self.window_len :]


jax.tree_util.register_dataclass(Model, data_fields=["params"],
                                 meta_fields=["name", "rate_hz", "window_len", "controls", "predict_window"])


def load_model(run_dir) -> Model:
    """The :class:`Model` of a run written by ``helijax fit`` or ``helijax reproduce`` (``RUN/model.json``)."""
    spec, params, meta = runs.load_run(run_dir)
    controls = tuple(meta.get("controls") or ()) or tuple(f"u{i}" for i in range(spec.num_controls(params)))
    if len(controls) != spec.num_controls(params):
        raise HelijaxError(f"{os.path.join(run_dir, runs.MODEL_JSON)}: {len(controls)} control names for a model "
                           f"of {spec.num_controls(params)} controls")
    return Model(params=params, name=spec.name, rate_hz=float(meta["rate_hz"]), window_len=int(meta["window_len"]),
                 controls=controls, predict_window=spec.predict_window)


# ----------------------------------------------------------------------------- jax.export


def _shapes(model: Model):
    b, = jax_export.symbolic_shape("b")
    F = features.row_size(model.num_controls)
    win = jax.ShapeDtypeStruct((b, model.window_len, F), jnp.float32)
    return win, jax.ShapeDtypeStruct((b, 13), jnp.float32), jax.ShapeDtypeStruct((b, model.num_controls), jnp.float32)


def export(model: Model, path) -> str:
    """Serialise ``predict`` and ``step`` (batched, symbolic batch size ``b``) with their metadata into ``path``."""
    win, state, u = _shapes(model)
    predict = jax_export.export(jax.jit(jax.vmap(model.predict)))(win)
    step = jax_export.export(jax.jit(jax.vmap(model.step)))(state, win, u)
    meta = {"format_version": EXPORT_FORMAT, "model": model.name, "rate_hz": model.rate_hz,
            "window_len": model.window_len, "controls": list(model.controls),
            "features_per_row": features.row_size(model.num_controls),
            "signatures": {"predict": "window [b, W, F] -> f [b, 6]",
                           "step": "(state [b, 13], window [b, W, F], u [b, C]) -> (state, window)"}}
    path = os.fspath(path)
    with outputs.atomic_file(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("meta.json", json.dumps(meta, indent=1))
        z.writestr("predict.jaxexport", bytes(predict.serialize()))
        z.writestr("step.jaxexport", bytes(step.serialize()))
    return path


@dataclasses.dataclass(frozen=True)
class ExportedModel:
    """A model read back from :func:`export`'s file: batched ``predict`` and ``step``, no helijax model code."""

    meta: dict
    _predict: Any
    _step: Any

    def predict(self, window_BxWxF):
        return self._predict.call(jnp.asarray(window_BxWxF, jnp.float32))

    def step(self, state_Bx13, window_BxWxF, u_BxC):
        return self._step.call(jnp.asarray(state_Bx13, jnp.float32), jnp.asarray(window_BxWxF, jnp.float32),
                               jnp.asarray(u_BxC, jnp.float32))


# meta.json's fields and their JSON types (bool is not a number here)
EXPORT_FIELDS = {"format_version": int, "model": str, "rate_hz": (int, float), "window_len": int, "controls": list,
                 "features_per_row": int}
EXPORT_MEMBERS = ("meta.json", "predict.jaxexport", "step.jaxexport")


def _check_export_meta(path: str, meta) -> dict:
    if not isinstance(meta, dict):
        raise HelijaxError(f"{path}: not a helijax export (meta.json holds a {type(meta).__name__}, not an object)")
    if meta.get("format_version") != EXPORT_FORMAT:
        raise HelijaxError(f"{path}: export format {meta.get('format_version')!r}, expected {EXPORT_FORMAT}")
    for key, kind in EXPORT_FIELDS.items():
        value = meta.get(key)
        if isinstance(value, bool) or not isinstance(value, kind):
            raise HelijaxError(f"{path}: meta.json: '{key}' missing or of the wrong type (got {value!r})")
    if not all(isinstance(c, str) for c in meta["controls"]) or meta["window_len"] < 1 or meta["rate_hz"] <= 0:
        raise HelijaxError(f"{path}: meta.json: controls, window_len or rate_hz out of their domain")
    if meta["features_per_row"] != features.row_size(len(meta["controls"])):
        raise HelijaxError(f"{path}: meta.json: features_per_row {meta['features_per_row']} does not match "
                           f"{len(meta['controls'])} controls")
    return meta


def load_exported(path) -> ExportedModel:
    """Read a file written by :func:`export`; a foreign or damaged file is one :class:`HelijaxError` line."""
    path = os.fspath(path)
    if os.path.exists(path) and not os.path.isfile(path):
        raise HelijaxError(f"{path}: not a regular file")
    try:
        with zipfile.ZipFile(path) as z:
            raw = {name: z.read(name) for name in EXPORT_MEMBERS}
        meta = json.loads(raw["meta.json"].decode("utf-8"))
    except KeyError as e:
        raise HelijaxError(f"{path}: not a helijax export (no member {e})") from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise HelijaxError(f"{path}: not a helijax export ({type(e).__name__}: {str(e)[:120]})") from None
    meta = _check_export_meta(path, meta)
    functions = []
    for name in ("predict.jaxexport", "step.jaxexport"):
        try:
            functions.append(jax_export.deserialize(bytearray(raw[name])))
        except Exception as e:  # noqa: BLE001 -- flatbuffers/struct raise anything on garbage bytes
            raise HelijaxError(f"{path}: member {name} is damaged or not a jax.export serialisation "
                               f"({type(e).__name__}: {str(e).splitlines()[0][:100] if str(e) else 'no detail'})"
                               ) from None
    return ExportedModel(meta, *functions)


# ----------------------------------------------------------------------------- relu-net compressed for control


RELU_NETS = ("relu-net", "relu-net-ms")  # the same model (Eq. 6-8), fitted one step ahead or K-step tuned


def fitted_relu_net(model: Model) -> bool:
    """``model`` is relu-net's six heads on a closed-form base, however it was fitted."""
    return model.name in RELU_NETS


def compress(model: Model, prepared, config=None) -> tuple[Model, Any]:
    """relu-net with its heads compressed (:mod:`helijax.models.relu_compress`): ``-> (model, choice)``.

    ``prepared`` is the data it was fitted on: unit activity and E[p pᵀ] come from
    its training split, the rank from its validation split (the test split is
    never read). The result predicts, steps and rolls out like ``model`` (same
    name, window and controls) at a fraction of the cost per sample.
    """
    if not fitted_relu_net(model):
        raise HelijaxError(f"only relu-net (and relu-net-ms) can be compressed (got {model.name})")
    cparams, choice = relu_compress.choose(model.params, prepared, (config or ReluCompressConfig()).validate())
    return dataclasses.replace(model, params=cparams, predict_window=relu_compress.predict_window), choice
