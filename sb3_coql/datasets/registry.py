"""
Registry of Minari dataset ids that sb3-coql builds itself instead of downloading, and the one way sb3-coql writes a
Minari dataset: :func:`staged_dataset_build`, in which a build killed midway leaves no dataset under its id.
"""

import contextlib
import fcntl
import json
import os
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import minari
from minari.dataset.minari_dataset import parse_dataset_id
from minari.namespace import NAMESPACE_METADATA_FILENAME
from minari.storage import get_dataset_path

from sb3_coql.files import BUILD_MARKER, InterruptedBuild, atomic_directory, atomic_write_bytes, interrupted_builds

# A builder writes the dataset into the local Minari storage (``MINARI_DATASETS_PATH``) and returns it.
DatasetBuilder = Callable[[], minari.MinariDataset]

_BUILDERS: dict[str, DatasetBuilder] = {}
# Ids sb3-coql built once and no longer builds: old id -> (the id that replaces it, why).
_RETIRED: dict[str, tuple[str, str]] = {}
_MINARI_ROOT_VARIABLE = "MINARI_DATASETS_PATH"
# The staging root of each build running in this process, by dataset id: a builder that stages its own dataset
# (navigation, bandit) inside build_dataset, which stages every builder, then writes once, not into a stage of a stage.
_STAGING: dict[str, Path] = {}


def register_dataset_builder(dataset_id: str, builder: DatasetBuilder) -> None:
    """Make ``dataset_id`` buildable: asking for it when it is not stored locally calls ``builder``."""
    _BUILDERS[dataset_id] = builder


def get_dataset_builder(dataset_id: str) -> DatasetBuilder | None:
    """The builder registered for ``dataset_id``, or ``None`` when it cannot be built locally."""
    return _BUILDERS.get(dataset_id)


def retire_dataset_id(dataset_id: str, replaced_by: str, reason: str) -> None:
    """
    Mark ``dataset_id`` as a version sb3-coql no longer builds (Minari's convention: changed data, new version).

    :param dataset_id: the old id, e.g. ``navigation/opt-v1``
    :param replaced_by: the id to use instead, e.g. ``navigation/opt-v1``
    :param reason: what changed, for the error message
    """
    _RETIRED[dataset_id] = (replaced_by, reason)


def retired_dataset_id(dataset_id: str) -> tuple[str, str] | None:
    """``(replacing id, reason)`` for a retired version (:func:`retire_dataset_id`), else ``None``."""
    return _RETIRED.get(dataset_id)


def list_buildable_datasets() -> list[str]:
    """Every dataset id that sb3-coql can build locally."""
    return sorted(_BUILDERS)


def _marker_target(build: InterruptedBuild) -> Path | None:
    try:
        return Path(json.loads((build.partial / BUILD_MARKER).read_text())["target"]).resolve()
    except (OSError, ValueError, KeyError, TypeError):
        return None


def interrupted_dataset_builds(dataset_id: str) -> list[InterruptedBuild]:
    """
    The partial folders that builds of ``dataset_id`` (:func:`staged_dataset_build`) left in the local Minari
    storage when they died, oldest first.

    The staging folders of all datasets sit in the storage's root, named after the last part of the id only, so
    ``sb3coql/hopper/medium-v0`` and ``sb3coql/walker2d/medium-v0`` share a name pattern: each folder's marker says
    which id it was building (one without a readable marker counts for every id of that name).
    """
    target = get_dataset_path(dataset_id)
    return [
        build
        for build in interrupted_builds(target, get_dataset_path())
        if _marker_target(build) in (None, target.resolve())
    ]


def _carry_namespace_metadata(dataset_id: str, staging: Path, root: Path) -> None:
    """
    Copy the namespace metadata Minari wrote in the staging root (``<namespace>/namespace_metadata.json``) to the
    real root where it has none, so that ``minari.list_local_namespaces`` lists the namespace as if Minari had
    built there.
    """
    namespace = parse_dataset_id(dataset_id)[0]
    if namespace is None:
        return
    parts = namespace.split("/")
    for depth in range(1, len(parts) + 1):
        inner = Path(*parts[:depth], NAMESPACE_METADATA_FILENAME)
        if (staging / inner).is_file() and not (root / inner).exists():
            atomic_write_bytes(root / inner, (staging / inner).read_bytes())


@contextlib.contextmanager
def staged_dataset_build(dataset_id: str, replace: bool = False) -> Iterator[Path]:
    """
    Build the Minari dataset ``dataset_id`` so that it appears in the local storage whole, or not at all.

    Inside the block ``MINARI_DATASETS_PATH`` points at a hidden staging root beside the datasets
    (``sb3_coql.files.atomic_directory``), so every Minari call that writes (``DataCollector``, which also keeps its
    temporary episodes there, ``create_dataset_from_buffers``, ``combine_datasets``, ``storage.update_metadata``)
    writes there; the dataset is renamed to its place once the block ends without an error, and the variable is
    restored either way. Datasets opened inside the block point into the staging root: load the result with
    ``minari.load_dataset(dataset_id)`` after the block. Minari itself can be read as usual inside the block (e.g.
    the parts of ``combine_datasets``), through datasets opened before it.

    A build that raises leaves nothing; a build killed midway leaves the previous dataset (or none) and a hidden
    partial folder, which the next build of the id reports (a ``UserWarning``) and removes, and which
    ``sb3_coql.files.interrupted_builds`` finds.

    Example::

        with staged_dataset_build("navigation/opt-v1", replace=True):
            collector = minari.DataCollector(env)
            ...
            collector.create_dataset("navigation/opt-v1", ...)
            collector.close()
        dataset = minari.load_dataset("navigation/opt-v1")

    :param dataset_id: the Minari id being built
    :param replace: replace a dataset stored under the id; the old one is kept until the new one is whole.
        Without it, a stored dataset is a ``FileExistsError`` before anything is built.
    :yield: the staging root (what ``MINARI_DATASETS_PATH`` points at in the block)
    """
    root = get_dataset_path()
    if _STAGING.get(dataset_id) == root:  # already staged by an enclosing build of the same id
        yield root
        return
    target = get_dataset_path(dataset_id)
    for build in interrupted_dataset_builds(dataset_id):
        warnings.warn(
            f"{build.describe()}. Building '{dataset_id}' again from scratch (the partial folder of a build that "
            "died on this machine is removed first).",
            UserWarning,
            stacklevel=3,
        )
    previous = os.environ.get(_MINARI_ROOT_VARIABLE)
    with atomic_directory(target, root=root, replace=replace) as staging:
        os.environ[_MINARI_ROOT_VARIABLE] = str(staging)
        _STAGING[dataset_id] = staging
        try:
            # combine_datasets makes only the dataset's own folder, not the namespace folders above it.
            (staging / dataset_id).parent.mkdir(parents=True, exist_ok=True)
            yield staging
            _carry_namespace_metadata(dataset_id, staging, root)
        finally:
            del _STAGING[dataset_id]
            if previous is None:
                os.environ.pop(_MINARI_ROOT_VARIABLE, None)
            else:
                os.environ[_MINARI_ROOT_VARIABLE] = previous


def build_dataset(dataset_id: str) -> minari.MinariDataset | None:
    """
    Build ``dataset_id`` into the local Minari storage, or load it if another process built it meanwhile.

    Builds are serialised with a lock file next to the datasets, so parallel workers (benchmarks, pytest-xdist)
    that ask for the same missing dataset build it once instead of failing on Minari's "already exists". Every
    builder runs inside :func:`staged_dataset_build`: a build killed midway leaves no dataset under the id, and the
    next call says so and builds it again.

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
        # Not listed but present: a folder Minari cannot read as a dataset, which the build replaces.
        with staged_dataset_build(dataset_id, replace=True):
            builder()
        return minari.load_dataset(dataset_id)
