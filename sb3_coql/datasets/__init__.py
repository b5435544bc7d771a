"""Datasets that sb3-coql can build locally, as Minari datasets, when they are asked for by id."""

from sb3_coql.datasets.builder import build_d4rl_datasets
from sb3_coql.datasets.d4rl import FlattenD4RLObservation, make_d4rl_env
from sb3_coql.datasets.registry import build_dataset, get_dataset_builder, list_buildable_datasets, register_dataset_builder

__all__ = [
    "FlattenD4RLObservation",
    "build_d4rl_datasets",
    "build_dataset",
    "get_dataset_builder",
    "list_buildable_datasets",
    "make_d4rl_env",
    "register_dataset_builder",
]
