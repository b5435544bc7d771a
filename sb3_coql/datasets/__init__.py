"""Datasets that sb3-coql can build locally, as Minari datasets, when they are asked for by id."""

from sb3_coql.datasets.registry import build_dataset, get_dataset_builder, list_buildable_datasets, register_dataset_builder

__all__ = ["build_dataset", "get_dataset_builder", "list_buildable_datasets", "register_dataset_builder"]
