"""``relu-net-ms``: the ReLU Network Model (Eq. 6–8) K-step fine-tuned through its own rollouts (η heads and base).

The same model as ``relu-net`` (same prediction, same parameter arrays); only
how it was fitted differs (:mod:`helijax.training.multistep`), so a saved run
says which it is and its configuration is :class:`~helijax.configs.ReluMultistepRecipe`.
"""

from __future__ import annotations

import dataclasses

from helijax.configs import ReluMultistepRecipe
from helijax.models import relu

RELU_NET_MS = dataclasses.replace(
    relu.RELU_NET, name="relu-net-ms", config_class=ReluMultistepRecipe, title="ReLU Network + K-step fine-tune",
    label="ReLU Net, K-step tuned", colour="#AA4499", marker="p",
    description="ReLU Network Model (Eq. 6-8), its six η heads (and, with training = joint, its base's "
                "coefficients) K-step fine-tuned through their own rollouts")
