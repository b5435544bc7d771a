"""sb3-coql: offline reinforcement learning with diffusion policies for Stable-Baselines3."""

import sb3_coql.datasets  # registers the buildable navigation and bandit datasets
import sb3_coql.envs  # noqa: F401  (registers sb3_coql/Navigation-v0, -v1 and sb3_coql/Bandit-v0)
from sb3_coql.coql import CoQL
from sb3_coql.diffusion_bc import DiffusionBC
from sb3_coql.diffusion_ql import DiffusionQL
from sb3_coql.edp import EDP
from sb3_coql.idql import IDQL
from sb3_coql.iql import IQL

__version__ = "0.1.0"

# Every algorithm of the package by its short name (as rl_zoo3 and the command-line tools name them).
ALGORITHMS = {
    "coql": CoQL,
    "diffusion_ql": DiffusionQL,
    "edp": EDP,
    "idql": IDQL,
    "iql": IQL,
    "diffusion_bc": DiffusionBC,
}

__all__ = ["ALGORITHMS", "EDP", "IDQL", "IQL", "CoQL", "DiffusionBC", "DiffusionQL", "__version__"]
