"""Reading a dataset source (Minari id or dataset, D4RL-style hdf5/npz file, dict of arrays) into one validated
``OfflineData``: ``load_offline_data``.

This is where the data itself is checked (keys, shapes, dtypes, finiteness, episode boundaries), once. The form it is
loaded into is ``sb3_coql.datasets.offline_data``; the checks against an env's spaces are ``sb3_coql.datasets.spaces``;
the datasets sb3-coql writes itself are its builders (``registry``, ``builder``, ``navigation``, ``bandit``).
"""

import dataclasses
import functools
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import h5py
import minari
import numpy as np
from minari.storage import get_dataset_path

from sb3_coql.datasets.d4rl import with_flat_observations
from sb3_coql.datasets.offline_data import DatasetError, DatasetSource, OfflineData
from sb3_coql.datasets.registry import (
    build_dataset,
    interrupted_dataset_builds,
    list_buildable_datasets,
    retired_dataset_id,
)
from sb3_coql.datasets.spaces import check_data_matches_spaces, check_spaces, refuse_images

# D4RL layout, shared by hdf5, npz and dict sources.
_REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
_NEXT_OBS_KEY = "next_observations"
_FLAG_KEYS = ("terminals", "timeouts")
_HDF5_SUFFIXES = (".hdf5", ".h5")
_NPZ_SUFFIX = ".npz"
_FILE_SUFFIXES = (*_HDF5_SUFFIXES, _NPZ_SUFFIX)

# Every integer of magnitude up to 2**24 has an exact float32 value (24-bit significand).
_FLOAT32_EXACT_INT_LIMIT = 2**24


def load_offline_data(
    dataset: DatasetSource,
    observation_space: gym.spaces.Space | None = None,
    action_space: gym.spaces.Space | None = None,
) -> OfflineData:
    """
    Load an offline dataset into fresh, checked float32 arrays; the source is never modified.

    Sources:

    - a Minari dataset id: loaded from local Minari storage (``MINARI_DATASETS_PATH``, else
      ``~/.minari/datasets``), else built locally when sb3-coql registers a builder for it;
    - a ``minari.MinariDataset``; ``recover_env`` then makes its *evaluation* env
      (``recover_environment(eval_env=True)``, which Minari falls back to the collection env for);
    - a path to a ``.hdf5``/``.h5`` or ``.npz`` file, or a dict of arrays, in the D4RL layout: flat
      ``observations``, ``actions``, ``rewards``, ``terminals``, ``timeouts`` and optionally
      ``next_observations``. A string that names an existing file, or ends in one of those
      suffixes, is a path; any other string is a Minari id.

    Flat (D4RL-style) data: episodes end where ``terminals | timeouts``; a trailing episode that
    does neither is truncated at the end of the data. Without ``next_observations``, s_{i+1} is
    ``observations[i + 1]`` of the same episode, so the last transition of an episode that ends by
    truncation has no s_{i+1} and is dropped (as D4RL's ``qlearning_dataset`` does; the one before
    becomes the truncated end, and an episode left with no transitions disappears), while a
    terminal transition is kept with ``observations[i]`` as a placeholder s_{i+1}: targets are
    never bootstrapped from a terminal s_{i+1}, so its value does not matter. A Minari episode
    that stops with neither flag set is truncated; rows named in errors about Minari data count
    transitions across its episodes in order.

    Numbers become float32 (integers only where float32 holds them exactly; float64 is rounded,
    as is standard) and 0/1 flags become bool; object, string and complex arrays are refused.

    Already loaded ``OfflineData`` is not loaded again: it is only checked against the spaces
    (``check_data_matches_spaces``) and returned as it is, the same object with the same arrays.

    :param dataset: Minari id, ``MinariDataset``, hdf5/npz path, dict of arrays, or ``OfflineData`` already
        loaded
    :param observation_space: when given, observations must have its shape
    :param action_space: when given, actions must have its shape and lie within its bounds
        (up to ``ACTION_BOUND_TOLERANCE``)
    :return: the transitions, grouped in episodes
    :raises DatasetError: naming the problem and the fix, for any data or space that cannot be used as given
    """
    if isinstance(dataset, OfflineData):
        check_data_matches_spaces(dataset, observation_space, action_space)
        return dataset
    source = _describe(dataset)
    try:
        # Unsupported spaces fail before any data is read.
        check_spaces(observation_space, action_space)
        data = dataclasses.replace(_load(dataset), source=source)
    except DatasetError as error:
        raise DatasetError(f"{source}: {error}") from None
    check_data_matches_spaces(data, observation_space, action_space)
    return data


def _describe(dataset: Any) -> str:
    if isinstance(dataset, minari.MinariDataset):
        return dataset.id
    if isinstance(dataset, Mapping):
        return "dict dataset"
    return str(dataset)


def _load(dataset: Any) -> OfflineData:
    if isinstance(dataset, minari.MinariDataset):
        return _from_minari(dataset)
    if isinstance(dataset, Mapping):
        return _from_flat(dataset)
    if isinstance(dataset, (str, os.PathLike)):
        path = Path(dataset)
        if not isinstance(dataset, str) or path.is_file() or path.suffix.lower() in _FILE_SUFFIXES:
            return _from_file(path)
        return _from_minari_id(dataset)
    raise DatasetError(
        f"cannot load a dataset from a {type(dataset).__name__}. Fix: pass a Minari dataset id, a "
        "minari.MinariDataset, a path to a .hdf5/.h5/.npz file, or a dict of arrays in the D4RL layout."
    )


def _from_minari_id(dataset_id: str) -> OfflineData:
    stored_at = get_dataset_path(dataset_id)
    retired = retired_dataset_id(dataset_id)
    if retired is not None:
        replaced_by, reason = retired
        where = f"a copy is stored at {stored_at}, but " if (stored_at / "data").exists() else ""
        raise DatasetError(
            f"'{dataset_id}' is a retired version: {where}sb3-coql no longer builds or loads it ({reason}). "
            f"Fix: use '{replaced_by}' (built locally on first use)."
        )
    if (stored_at / "data").exists():
        try:
            dataset = minari.load_dataset(dataset_id)
        except Exception as error:  # whatever Minari raises on a damaged folder, the fix is the same
            raise DatasetError(
                f"'{dataset_id}' is stored at {stored_at} but Minari cannot read it ({error!r}). "
                "Fix: delete that folder and download or build the dataset again."
            ) from error
        return _from_minari(dataset)
    built = build_dataset(dataset_id)
    if built is not None:
        return _from_minari(built)
    root = get_dataset_path()
    build_command = "`python -m sb3_coql.datasets build --env <EnvId> --expert-policy <policy.zip>`"
    if dataset_id.startswith("sb3coql/"):
        # Made by sb3-coql's D4RL-style builder: nothing to download, build it here or copy it from where it was built.
        fix = (
            f"Fix: build it with {build_command} (see README, 'Building D4RL-style datasets'), or set "
            "MINARI_DATASETS_PATH to the folder it was built into"
        )
    else:
        fix = (
            f"Fix: on a machine with internet run `minari download {dataset_id}`, then copy the folder "
            f"'{dataset_id}' from its Minari datasets folder into {root}, or set MINARI_DATASETS_PATH to a folder "
            "that holds it"
        )
    # A build that died (killed, out of memory) leaves only a hidden partial folder: the likeliest cause, said first.
    interrupted = interrupted_dataset_builds(dataset_id)
    if interrupted:
        earlier = f" (and {len(interrupted) - 1} earlier partial folder(s) of it)" if len(interrupted) > 1 else ""
        rebuild = (
            f"{build_command} with the same arguments"
            if dataset_id.startswith("sb3coql/")
            else "the code that built it"
        )
        what = (
            f"'{dataset_id}' is not stored locally: {interrupted[-1].describe()}{earlier}. Fix: run {rebuild} again; "
            "it removes the partial folder left on this machine and builds from scratch. Otherwise, as for any "
            "dataset not stored locally nor buildable by sb3-coql:"
        )
    else:
        what = f"'{dataset_id}' is neither stored locally nor buildable by sb3-coql."
    raise DatasetError(
        f"{what} Minari looked in {root} (MINARI_DATASETS_PATH, else ~/.minari/datasets). {fix}. "
        f"Stored locally: {sorted(minari.list_local_datasets()) or 'none'}. "
        f"Buildable by sb3-coql: {list_buildable_datasets() or 'none'}."
    )


def _from_minari(dataset: minari.MinariDataset) -> OfflineData:
    """Flatten the episodes into the D4RL layout (with ``next_observations``) and load that."""
    # D4RL/kitchen (and other goal-conditioned data) store dict observations: read them flattened
    # (sb3_coql.datasets.d4rl).
    dataset = with_flat_observations(dataset)
    check_spaces(dataset.observation_space, dataset.action_space)
    columns: dict[str, list[np.ndarray]] = {key: [] for key in (*_REQUIRED_KEYS, _NEXT_OBS_KEY)}
    successes: list[bool | None] = []
    for episode in dataset.iterate_episodes():
        n_steps = len(episode)
        observations = np.asarray(episode.observations)
        if n_steps == 0:
            raise DatasetError(
                f"episode {episode.id} has no transitions (only its reset observation). "
                "Fix: drop it, e.g. dataset.filter_episodes(lambda episode: len(episode) > 0)."
            )
        if len(observations) != n_steps + 1:
            raise DatasetError(
                f"episode {episode.id} has {len(observations)} observations for {n_steps} steps; Minari stores "
                "steps + 1 (the reset observation first). Fix: rebuild the dataset with minari.DataCollector."
            )
        per_step = {
            "actions": np.asarray(episode.actions),
            "rewards": np.asarray(episode.rewards),
            "terminations": np.asarray(episode.terminations),
            "truncations": np.asarray(episode.truncations),
        }
        wrong_lengths = {key: array.shape[:1] for key, array in per_step.items() if array.shape[:1] != (n_steps,)}
        if wrong_lengths:
            raise DatasetError(
                f"episode {episode.id} has {n_steps} steps, but the leading dimension of {wrong_lengths} does not "
                "match (one entry per step). Fix: rebuild the dataset with minari.DataCollector."
            )
        terminations = _to_flags(f"terminations of episode {episode.id}", per_step["terminations"])
        truncations = _to_flags(f"truncations of episode {episode.id}", per_step["truncations"])
        ends_early = terminations[:-1] | truncations[:-1]
        if ends_early.any():
            raise DatasetError(
                f"episode {episode.id} is marked terminated/truncated at step {int(np.argmax(ends_early))}, before "
                f"its last step {n_steps - 1}. Fix: split it into separate episodes at those steps."
            )
        # A stored episode is whole: one that stops without either flag was cut, i.e. truncated.
        truncations[-1] |= not terminations[-1]
        columns["observations"].append(observations[:-1])
        columns[_NEXT_OBS_KEY].append(observations[1:])
        columns["actions"].append(per_step["actions"])
        columns["rewards"].append(per_step["rewards"])
        columns["terminals"].append(terminations)
        columns["timeouts"].append(truncations)
        is_success = episode.infos.get("is_success") if isinstance(episode.infos, Mapping) else None
        successes.append(None if is_success is None else bool(np.asarray(is_success)[-1]))
    if not successes:
        raise DatasetError(f"{dataset.id} has no episodes. Fix: collect some episodes into it first.")
    try:
        flat = {key: np.concatenate(parts) for key, parts in columns.items()}
    except ValueError as error:  # episodes whose rows differ in shape
        raise DatasetError(
            f"the episodes of {dataset.id} cannot be joined ({error}). Fix: store every episode with the rows its "
            "observation and action spaces give (rebuild the dataset with minari.DataCollector)."
        ) from None
    data = _from_flat(flat)
    has_successes = all(success is not None for success in successes)
    return dataclasses.replace(
        data,
        episode_successes=np.array(successes, dtype=bool) if has_successes else None,
        recover_env=None if dataset.env_spec is None else functools.partial(dataset.recover_environment, eval_env=True),
    )


def _from_file(path: Path) -> OfflineData:
    if not path.is_file():
        raise DatasetError(f"there is no file at {path}. Fix: check the path (relative paths start at {Path.cwd()}).")
    suffix = path.suffix.lower()
    if suffix not in _FILE_SUFFIXES:
        raise DatasetError(
            f"{path} has suffix '{suffix}', which is not a supported dataset file. "
            f"Fix: save the data as {'/'.join(_FILE_SUFFIXES)} in the D4RL layout, or pass a Minari dataset id."
        )
    try:
        file = h5py.File(path, "r") if suffix in _HDF5_SUFFIXES else np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as error:
        raise DatasetError(
            f"cannot read {path} ({error}). Fix: check that the file is complete and not damaged."
        ) from None
    if not isinstance(file, (h5py.File, np.lib.npyio.NpzFile)):
        raise DatasetError(
            f"{path} holds a single array, not named arrays. Fix: save it with np.savez(path, **arrays)."
        )
    # Opened read-only, and only the D4RL keys are read: e.g. D4RL's 'infos/*' stay on disk.
    with file:
        return _from_flat(file)


def _from_flat(source: Mapping[str, Any]) -> OfflineData:
    """Check and convert D4RL-layout arrays, then cut them into episodes."""
    present = list(source.keys())
    missing = [key for key in _REQUIRED_KEYS if key not in source]
    if missing:
        raise DatasetError(
            f"missing required keys {missing}; present keys are {present}. Fix: provide {list(_REQUIRED_KEYS)} "
            f"(and optionally '{_NEXT_OBS_KEY}'), one row per transition; use all-False 'timeouts' when the data "
            "has no time limits."
        )
    keys = [*_REQUIRED_KEYS, *([_NEXT_OBS_KEY] if _NEXT_OBS_KEY in source else [])]
    arrays = {key: _read_array(source, key) for key in keys}
    lengths = {key: len(array) for key, array in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise DatasetError(
            f"arrays have different lengths: {lengths}. Fix: give every key exactly one row per transition."
        )
    if lengths["rewards"] == 0:
        raise DatasetError("the dataset has 0 transitions. Fix: pass data with at least one transition.")
    _check_shapes(arrays)
    refuse_images(arrays["observations"].shape[1:], arrays["observations"].dtype, "'observations'")
    for key in keys:
        arrays[key] = _to_flags(key, arrays[key]) if key in _FLAG_KEYS else _to_float32(key, arrays[key])
    return _cut_episodes(arrays)


def _read_array(source: Mapping[str, Any], key: str) -> np.ndarray:
    try:
        value = source[key]
        # np.asarray would turn a group into an array of its member names.
        array = None if isinstance(value, h5py.Group) else np.asarray(value)
    except (ValueError, TypeError, OSError) as error:  # ragged lists, npz object arrays (never unpickled), bad files
        raise DatasetError(
            f"'{key}' cannot be read as one numeric array ({error}). "
            f"Fix: store '{key}' as a rectangular numeric array, one row per transition."
        ) from None
    if array is None:
        raise DatasetError(f"'{key}' is an HDF5 group, not an array. Fix: store '{key}' as a top-level dataset.")
    if array.ndim == 0:
        raise DatasetError(
            f"'{key}' is a single value ({array!r}), not an array. Fix: give '{key}' one row per transition."
        )
    return array


def _check_shapes(arrays: dict[str, np.ndarray]) -> None:
    observations, actions = arrays["observations"], arrays["actions"]
    if observations.ndim < 2 or observations[0].size == 0:
        raise DatasetError(
            f"'observations' must have shape (n, *obs_shape) with values in each row; got {observations.shape}. "
            "Fix: for scalar observations reshape to (n, 1)."
        )
    if actions.ndim != 2 or actions.shape[1] == 0:
        raise DatasetError(
            f"'actions' must have shape (n, action_dim) with action_dim >= 1; got {actions.shape}. "
            "Fix: reshape to (n, action_dim), e.g. (n, 1) for scalar actions."
        )
    for key in ("rewards", *_FLAG_KEYS):
        if arrays[key].ndim != 1:
            raise DatasetError(
                f"'{key}' must have shape (n,); got {arrays[key].shape}. "
                f"Fix: if it holds one value per transition, flatten it with .reshape(-1)."
            )
    if _NEXT_OBS_KEY in arrays and arrays[_NEXT_OBS_KEY].shape != observations.shape:
        raise DatasetError(
            f"'{_NEXT_OBS_KEY}' has shape {arrays[_NEXT_OBS_KEY].shape} but 'observations' has {observations.shape}. "
            "Fix: store s_{i+1} for every transition, in the same shape as s_i."
        )


def _refuse_non_numeric(key: str, array: np.ndarray) -> None:
    if array.dtype.kind not in "biuf":
        raise DatasetError(
            f"'{key}' has dtype {array.dtype}, which is not real-valued numbers. Fix: store '{key}' as float32 "
            "(object, string and complex arrays are refused rather than guessed at)."
        )


def _to_float32(key: str, array: np.ndarray) -> np.ndarray:
    _refuse_non_numeric(key, array)
    if array.dtype.kind in "iu" and (array.max() > _FLOAT32_EXACT_INT_LIMIT or array.min() < -_FLOAT32_EXACT_INT_LIMIT):
        raise DatasetError(
            f"'{key}' holds integers beyond ±{_FLOAT32_EXACT_INT_LIMIT}, which float32 cannot store exactly. "
            f"Fix: rescale '{key}' or convert it to float32 yourself if the rounding is acceptable."
        )
    # float64 -> float32 is the standard (lossy in the last digits) step; values beyond the float32
    # range become inf, which the finiteness check below reports instead of numpy warning.
    with np.errstate(over="ignore"):
        converted = array.astype(np.float32)
    _check_finite(key, converted)
    return converted


def _to_flags(key: str, array: np.ndarray) -> np.ndarray:
    _refuse_non_numeric(key, array)
    if array.dtype.kind == "f":
        _check_finite(key, array)
    not_flag = (array != 0) & (array != 1)
    if not_flag.any():
        first = int(np.argmax(not_flag))
        raise DatasetError(
            f"'{key}' must hold only 0/1 or True/False, but {int(not_flag.sum())} values do not, the first in row "
            f"{first} ({array[first]}). Fix: store '{key}' as booleans."
        )
    return array.astype(bool)


def _check_finite(key: str, array: np.ndarray) -> None:
    bad = ~np.isfinite(array)
    if bad.any():
        bad_rows = bad.any(axis=tuple(range(1, bad.ndim)))
        raise DatasetError(
            f"'{key}' has {int(bad.sum())} NaN/inf values (counting values beyond the float32 range), the first in "
            f"row {int(np.argmax(bad_rows))}. Fix: repair or remove those transitions before loading; they are not "
            "dropped for you."
        )


def _cut_episodes(arrays: dict[str, np.ndarray]) -> OfflineData:
    terminals, truncations = arrays["terminals"], arrays["timeouts"].copy()
    # The data stops after the last row: an episode still running there is truncated.
    truncations[-1] |= not terminals[-1]
    ends = terminals | truncations
    episode_ids = np.concatenate(([0], np.cumsum(ends[:-1])))
    observations = arrays["observations"]
    if _NEXT_OBS_KEY in arrays:
        next_observations = arrays[_NEXT_OBS_KEY]
        keep = np.ones(len(ends), dtype=bool)
    else:
        next_observations = observations.copy()  # terminal rows keep s_i as placeholder s_{i+1}
        next_observations[:-1][~ends[:-1]] = observations[1:][~ends[:-1]]
        keep = ~(ends & ~terminals)  # a truncated end has no s_{i+1}
        same_episode = episode_ids[:-1] == episode_ids[1:]
        truncations[:-1] |= same_episode & ~keep[1:]  # the transition before a dropped end becomes the cut
    if not keep.any():
        raise DatasetError(
            "0 transitions are left after dropping the truncated episode ends, which have no next observation. "
            f"Fix: add '{_NEXT_OBS_KEY}' or pass longer episodes."
        )
    kept_episodes = episode_ids[keep]
    return OfflineData(
        observations=observations[keep],
        actions=arrays["actions"][keep],
        rewards=arrays["rewards"][keep],
        next_observations=next_observations[keep],
        terminations=terminals[keep],
        truncations=truncations[keep],
        # Renumber so that episodes left with no transitions leave no gap in the ids.
        episode_ids=np.unique(kept_episodes, return_inverse=True)[1].astype(np.int64).reshape(-1),
    )
