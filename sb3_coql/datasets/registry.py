"""Registry of Minari dataset ids that sb3-coql builds itself instead of downloading."""

import fcntl
from collections.abc import Callable

import minari
from minari.storage import get_dataset_path

# A builder writes the dataset into the local Minari storage (``MINARI_DATASETS_PATH``) and returns it.
DatasetBuilder = Callable[[], minari.MinariDataset]

_BUILDERS: dict[str, DatasetBuilder] = {}


def register_dataset_builder(dataset_id: str, builder: DatasetBuilder) -> None:
    """Make ``dataset_id`` buildable: asking for it when it is not stored locally calls ``builder``."""
    _BUILDERS[dataset_id] = builder


def get_dataset_builder(dataset_id: str) -> DatasetBuilder | None:
    """The builder registered for ``dataset_id``, or ``None`` when it cannot be built locally."""
    return _BUILDERS.get(dataset_id)


def list_buildable_datasets() -> list[str]:
    """Every dataset id that sb3-coql can build locally."""
    return sorted(_BUILDERS)


def build_dataset(dataset_id: str) -> minari.MinariDataset | None:
    """
    Build ``dataset_id`` into the local Minari storage, or load it if another process built it meanwhile.

    Builds are serialised with a lock file next to the datasets, so parallel workers (benchmarks, pytest-xdist)
    that ask for the same missing dataset build it once instead of failing on Minari's "already exists".

    :return: the dataset, or ``None`` when no builder is registered for ``dataset_id``
    """
    builder = get_dataset_builder(dataset_id)
    if builder is None:
        return None
    root = get_dataset_path()
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".sb3_coql_build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if dataset_id in minari.list_local_datasets():
            return minari.load_dataset(dataset_id)
        return builder()
