"""Simulator presets: every default of a data-generation run, with units."""

from __future__ import annotations

import dataclasses

from helijax.configs import PROTOCOL
from helijax.errors import HelijaxError
from helijax.sim.maneuvers import NAMES
from helijax.sim.params import by_name

MEASUREMENTS = ("smoother", "exact")


@dataclasses.dataclass(frozen=True)
class SimPreset:
    """One data set's recipe. Hashable, so it can be a static argument of ``jit``."""

    name: str
    parts_per_maneuver: tuple[int, ...]  # [19] parts of each family, in maneuvers.NAMES order
    part_s: float = PROTOCOL.part_s  # s, logged length of a part (the paper's 10 s parts, Sec. V-A)
    warmup_s: float = 3.0  # s, flown but not logged, so hidden states are off trim at t = 0
    rate_hz: float = 100.0  # Hz, log rate (the Stanford logs' 100 Hz)
    # What is logged: "smoother" — the Stanford chain (IMU + vision + magnetometer → onboard EKF that
    # the pilot flies on → RTS smoother → logged r, q, v, ω, f̃ from them); "exact" — the true states,
    # pilot on the truth (tests and ablations). Integration is the same in both: 4 RK4 steps per log
    # interval on the IMU's 3 ms clock (steps of 1–3 ms; the fastest lag is a 15–20 ms tail servo).
    measurement: str = "smoother"
    chunk_size: int = 64  # parts per jitted vmap call (one compilation per preset)
    max_rounds: int = 6  # regeneration rounds for parts that depart from controlled flight

    def __post_init__(self):
        if self.measurement not in MEASUREMENTS:
            raise HelijaxError(f"unknown measurement {self.measurement!r}; choose one of {MEASUREMENTS}")
        if self.rate_hz != 100.0:
            raise HelijaxError("the IMU-aligned integration grid needs the 100 Hz log rate")

    @property
    def num_parts(self) -> int:
        return sum(self.parts_per_maneuver)

    @property
    def log_steps(self) -> int:
        return int(round(self.part_s * self.rate_hz))

    @property
    def warmup_steps(self) -> int:
        return int(round(self.warmup_s * self.rate_hz))


def _spread(total: int) -> tuple[int, ...]:
    """``total`` parts over the 19 families, the remainder to the first ones (629 = 19·33 + 2)."""
    base, extra = divmod(total, len(NAMES))
    return tuple(base + (i < extra) for i in range(len(NAMES)))


PRESETS = {
    # CI/tests: every family twice, one chunk.
    "tiny": SimPreset(name="tiny", parts_per_maneuver=_spread(2 * len(NAMES)), chunk_size=2 * len(NAMES)),
    # The paper's size: 629 parts of 10 s = 6290 s over 19 maneuvers (Sec. V-A).
    "paper": SimPreset(name="paper", parts_per_maneuver=_spread(629), chunk_size=160),
    # Four times the paper's data (make bench's fit time against data size).
    "paper-4x": SimPreset(name="paper-4x", parts_per_maneuver=_spread(4 * 629), chunk_size=160),
}
# The same with exact states logged and flown on (no sensors): for tests and ablations.
PRESETS.update({f"{k}-exact": dataclasses.replace(v, name=f"{k}-exact", measurement="exact")
                for k, v in list(PRESETS.items())})


def get_preset(preset) -> SimPreset:
    """A :class:`SimPreset` from itself or its name; :class:`HelijaxError` for anything else."""
    return by_name(preset, SimPreset, PRESETS, "simulator preset")
