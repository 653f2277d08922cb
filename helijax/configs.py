"""Study configurations: every default of a full run, with units, in one place.

``paper`` is the paper's protocol (Section V) on the simulator's ``paper``
preset; ``tiny`` is the same study shrunk until it runs in seconds on a CPU,
for tests and CI. Model-specific recipes (ReLU training, simulator presets)
live beside their code and are named here.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    name: str
    sim_preset: str  # simulator preset used when no DATA directory is given
    rate_hz: float = 50.0  # model sample rate, Hz (Section V-D: "downsample to 50 Hz")
    horizon_s: float = 0.5  # history horizon H, s (Section V-D)
    split_sizes: tuple[int, int, int] = (318, 152, 159)  # train/val/test parts of 629 (Section V-A)
    relu_hidden_units: int = 2500  # N per head (Section V-D)
    relu_recipe: str = "fast"  # ReLU training recipe: "fast" (ours) or "paper" (Section V-B)
    relu_steps: int | None = None  # override the recipe's step count (None: the recipe's own)
    init_ablation_hidden_units: int = 2500  # N for gaussian-vs-exemplar (paper used 5000)
    init_ablation_steps: int | None = 5000  # ReLU steps of each init-ablation run (None: the main run's)
    fig3_parts: int = 3  # test parts shown in Fig. 3
    fig7_units: int = 12  # hidden units shown in Fig. 7
    fig6_hidden_units: tuple[int, ...] = (10, 100, 500, 1000, 2500)  # N grid of reproduce's Fig. 6, units
    fig6_steps: int | None = 5000  # ReLU steps per Fig. 6 point in reproduce (short: the figure shows the trend)
    sweep_hidden_units: tuple[int, ...] = (10, 50, 100, 250, 500, 1000, 2500, 5000)  # Fig. 6 grid, units
    sweep_horizon_s: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0)  # H grid, s
    sweep_steps: int | None = None  # ReLU steps per sweep point (None: the recipe's own)
    rollout_horizons_s: tuple[float, ...] = (0.5, 1.0, 2.0)  # multi-step evaluation horizons, s


PAPER = StudyConfig(name="paper", sim_preset="paper")

# Sized for CI: every ReLU stage uses one recipe (N = 16, 100 steps), so one compilation serves them all.
TINY = StudyConfig(
    name="tiny",
    sim_preset="tiny",
    relu_hidden_units=16,
    relu_steps=100,
    init_ablation_hidden_units=16,
    init_ablation_steps=100,
    fig3_parts=2,
    fig7_units=4,
    fig6_hidden_units=(16,),
    fig6_steps=100,
    sweep_hidden_units=(16,),
    sweep_horizon_s=(0.2,),
    sweep_steps=100,
    rollout_horizons_s=(0.5, 1.0),
)

CONFIGS = {c.name: c for c in (PAPER, TINY)}


def get(name: str) -> StudyConfig:
    """The named study config (``paper`` or ``tiny``)."""
    from helijax.errors import HelijaxError

    if name not in CONFIGS:
        raise HelijaxError(f"unknown config '{name}' (choose from {', '.join(CONFIGS)})")
    return CONFIGS[name]
