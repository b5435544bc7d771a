"""Environments shipped with sb3-coql, registered with Gymnasium on import."""

import gymnasium as gym

from sb3_coql.envs.bandit import BanditEnv
from sb3_coql.envs.navigation import (
    GOAL_RADIUS_V1,
    MAX_EPISODE_STEPS,
    NavigationDemonstrator,
    NavigationEnv,
)

# Version 0 backs the navigation/*-v1 datasets; version 1 (a goal disc with half a step of slack, the same optimum)
# backs navigation/*-v2.
NAVIGATION_ENV_ID = "sb3_coql/Navigation-v0"
NAVIGATION_V1_ENV_ID = "sb3_coql/Navigation-v1"
BANDIT_ENV_ID = "sb3_coql/Bandit-v0"

# Importing this package twice (or reloading it) must not re-register, which gymnasium warns about. Version 0 takes
# the class's default radius (GOAL_RADIUS), as it always has, so the specs its datasets recorded stay the same.
for _env_id, _kwargs in ((NAVIGATION_ENV_ID, {}), (NAVIGATION_V1_ENV_ID, {"goal_radius": GOAL_RADIUS_V1})):
    if _env_id not in gym.registry:
        gym.register(
            id=_env_id,
            entry_point="sb3_coql.envs.navigation:NavigationEnv",
            max_episode_steps=MAX_EPISODE_STEPS,
            kwargs=_kwargs,
        )

# Every episode of the bandit is one step that terminates, so it needs no time limit.
if BANDIT_ENV_ID not in gym.registry:
    gym.register(id=BANDIT_ENV_ID, entry_point="sb3_coql.envs.bandit:BanditEnv")

__all__ = [
    "BANDIT_ENV_ID",
    "NAVIGATION_ENV_ID",
    "NAVIGATION_V1_ENV_ID",
    "BanditEnv",
    "NavigationDemonstrator",
    "NavigationEnv",
]
