"""
The dataset path of sb3-coql, in one layer above ``sb3_coql.envs`` and below the training machinery
(``sb3_coql.common``), which it never imports:

- ``offline_data``: the types, ``OfflineData`` (the loaded transitions), ``DatasetSource``, ``DatasetError``;
- ``loading``: ``load_offline_data``, reading any source into a validated ``OfflineData``, once;
- ``filtering``: ``top_episodes``, the best whole episodes by return (filtered behaviour cloning's data);
- ``spaces``: the env side, ``check_spaces``, ``check_data_matches_spaces`` and ``resolve_env``;
- ``d4rl``: Minari's D4RL successors (flat Kitchen observations, ``make_d4rl_env``, D4RL's reference returns);
- ``registry``: dataset ids that sb3-coql builds locally instead of downloading;
- builders, registered on import: ``navigation`` and ``bandit`` (the paper's toy datasets) and the D4RL-style
  ``builder`` (orchestration) with ``rollouts`` and ``medium_sac``; its command line is
  ``python -m sb3_coql.datasets build``.
"""

# Importing the bandit and navigation modules registers their datasets as buildable.
from sb3_coql.datasets.bandit import BANDIT_GAUSSIAN
from sb3_coql.datasets.builder import QUALITIES, SIZES, DatasetSize, build_d4rl_datasets, dataset_id_for
from sb3_coql.datasets.d4rl import (
    D4RL_REFERENCE_SCORES,
    FlattenD4RLObservation,
    d4rl_task,
    is_d4rl_successor,
    make_d4rl_env,
    reference_scores,
)
from sb3_coql.datasets.filtering import EpisodeSelection, FilteredOfflineData, top_episodes
from sb3_coql.datasets.loading import load_offline_data
from sb3_coql.datasets.navigation import NAVIGATION_DATASET_IDS, NAVIGATION_V2_DATASET_IDS, navigation_env_id
from sb3_coql.datasets.offline_data import DatasetError, DatasetSource, OfflineData
from sb3_coql.datasets.registry import (
    DatasetBuilder,
    build_dataset,
    get_dataset_builder,
    list_buildable_datasets,
    register_dataset_builder,
)
from sb3_coql.datasets.spaces import ACTION_BOUND_TOLERANCE, check_data_matches_spaces, check_spaces, resolve_env

__all__ = [
    "ACTION_BOUND_TOLERANCE",
    "BANDIT_GAUSSIAN",
    "D4RL_REFERENCE_SCORES",
    "NAVIGATION_DATASET_IDS",
    "NAVIGATION_V2_DATASET_IDS",
    "QUALITIES",
    "SIZES",
    "DatasetBuilder",
    "DatasetError",
    "DatasetSize",
    "DatasetSource",
    "EpisodeSelection",
    "FilteredOfflineData",
    "FlattenD4RLObservation",
    "OfflineData",
    "build_d4rl_datasets",
    "build_dataset",
    "check_data_matches_spaces",
    "check_spaces",
    "d4rl_task",
    "dataset_id_for",
    "get_dataset_builder",
    "is_d4rl_successor",
    "list_buildable_datasets",
    "load_offline_data",
    "make_d4rl_env",
    "navigation_env_id",
    "reference_scores",
    "register_dataset_builder",
    "resolve_env",
    "top_episodes",
]
