"""
Per-environment hyperparameters from the rl-zoo style YAML files shipped in the package,
``sb3_coql/zoo/configs/<algo>.yml`` (:data:`ZOO_CONFIGS`).

Each file maps an env id to an rl_zoo3 entry (``n_timesteps`` in gradient steps, ``policy``, ``dataset`` and
constructor arguments), exactly what ``python -m rl_zoo3.train --conf-file <ZOO_CONFIGS>/<algo>.yml`` reads. Where
a paper's values differ between datasets of one env, the optional top-level ``per_dataset`` section holds
them, keyed by env id, then by dataset id::

    Hopper-v5:                       # the default dataset and its values: what rl_zoo3 reads
      n_timesteps: 2000000
      policy: MlpPolicy
      dataset: mujoco/hopper/medium-expert-v0
      max_grad_norm: 5.0
    per_dataset:                     # not an env id, so rl_zoo3 never reads it
      Hopper-v5:
        mujoco/hopper/medium-v0:
          max_grad_norm: 9.0

``load_hyperparameters(algo, env_id, dataset="mujoco/hopper/medium-v0")`` and
``python -m sb3_coql.zoo train ... --dataset mujoco/hopper/medium-v0`` apply those values over the env's entry.

Where rl_zoo3 evaluates a string as Python (``policy_kwargs: "dict(net_arch=[64, 64])"``, ``lin_3e-4``), the few
forms such strings take are parsed (:func:`sb3_coql.config_strings.parse_config_value`), never evaluated.
"""

from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from sb3_coql.config_strings import SCHEDULE_KEYS, parse_config_value

# Package data (setup.py), found from the installed package, so a wheel has its configs. Only the folder is read:
# importing sb3_coql.zoo would import rl_zoo3, which this layer does not need. A real folder on disk, as rl_zoo3's
# --conf-file needs a path (a zip-imported package is not supported).
ZOO_CONFIGS = Path(resources.files("sb3_coql")) / "zoo" / "configs"
# Keys of a zoo entry that say how to run, not how to build the model.
RUN_KEYS = ("n_timesteps", "policy", "dataset")
# The top-level key that holds the per-dataset values (never an env id).
PER_DATASET_KEY = "per_dataset"
# Constructor arguments whose string value rl_zoo3 reads as a Python expression; other strings are the value itself.
EXPRESSION_KEYS = ("policy_kwargs",)
# Constructor arguments that only learn(online=True) reads: offline training is the same whatever their value.
ONLINE_ONLY_KEYS = (
    "buffer_size", "learning_starts", "train_freq", "gradient_steps", "offline_data_ratio", "warmup_actions",
    "online_actor_learning_rate",
)


def without_online_settings(hyperparameters: dict[str, Any]) -> dict[str, Any]:
    """``hyperparameters`` less the fine-tuning settings (``ONLINE_ONLY_KEYS``): what offline training depends on."""
    return {key: value for key, value in hyperparameters.items() if key not in ONLINE_ONLY_KEYS}


def _read_config(algo: str, config_dir: Path) -> tuple[Path, dict[str, Any]]:
    path = Path(config_dir) / f"{algo}.yml"
    if not path.is_file():
        raise FileNotFoundError(
            f"No hyperparameter file {path}: add {algo}.yml to {config_dir} with an entry for the env (the shipped "
            f"files are in {ZOO_CONFIGS})"
        )
    return path, yaml.safe_load(path.read_text()) or {}


def check_offline_entry(entry: dict[str, Any], source: str) -> None:
    """
    Refuse zoo keys that have no meaning for offline training.

    ``normalize`` would wrap the env in a ``VecNormalize`` whose statistics never update, because the env is never
    stepped during training; the algorithms normalise observations with the dataset's statistics themselves.

    :param entry: a zoo entry (or the overrides applied to one)
    :param source: where the entry comes from, for the error message
    :raises ValueError: when the entry sets ``normalize``
    """
    if entry.get("normalize"):
        raise ValueError(
            f"{source} sets normalize: {entry['normalize']!r}, but offline training never steps the env, so "
            "VecNormalize statistics would never be learned. Remove it: the algorithms normalise observations with "
            "the dataset's mean and std (normalize_observations=True, saved with the model), and rescale rewards "
            "with reward_scale / reward_bias / normalize_returns."
        )


def dataset_overrides(algo: str, env_id: str, dataset: str, config_dir: Path = ZOO_CONFIGS) -> dict[str, Any]:
    """
    The values that training ``algo`` on ``dataset`` changes in the ``env_id`` entry, ``dataset`` included.

    :return: ``{"dataset": dataset, **per_dataset[env_id][dataset]}`` (only ``dataset`` when the file lists no
        values for it: the env's entry then applies unchanged)
    """
    path, configs = _read_config(algo, config_dir)
    if env_id not in configs:
        raise KeyError(
            f"{path} has no entry for {env_id!r}; it has {sorted(k for k in configs if k != PER_DATASET_KEY)}"
        )
    per_env = (configs.get(PER_DATASET_KEY) or {}).get(env_id) or {}
    overrides = dict(per_env.get(dataset) or {})
    if "dataset" in overrides:
        raise ValueError(
            f"{path}: {PER_DATASET_KEY}.{env_id}.{dataset} must not set 'dataset' (its key already says it)"
        )
    check_offline_entry(overrides, f"{path} ({PER_DATASET_KEY}.{env_id}.{dataset})")
    return {"dataset": dataset, **overrides}


def load_zoo_entry(
    algo: str, env_id: str, dataset: str | None = None, config_dir: Path = ZOO_CONFIGS
) -> dict[str, Any]:
    """
    The whole zoo entry of ``algo`` for ``env_id``, run keys included, as rl_zoo3 would read it (with
    ``dataset``: that dataset and its ``per_dataset`` values). ``policy_kwargs`` stays as written.
    """
    path, configs = _read_config(algo, config_dir)
    if env_id == PER_DATASET_KEY or env_id not in configs:
        raise KeyError(
            f"{path} has no entry for {env_id!r}; it has {sorted(k for k in configs if k != PER_DATASET_KEY)}"
        )
    entry = dict(configs[env_id])
    check_offline_entry(entry, f"{path} ({env_id})")
    if dataset is not None:
        entry.update(dataset_overrides(algo, env_id, dataset, config_dir))
    missing = [key for key in ("n_timesteps", "policy") if key not in entry]
    if missing:
        raise KeyError(
            f"{path}: the entry for {env_id!r} has no {missing}; every zoo entry needs n_timesteps and policy"
        )
    return entry


def load_hyperparameters(
    algo: str, env_id: str, dataset: str | None = None, config_dir: Path = ZOO_CONFIGS
) -> tuple[int, dict[str, Any]]:
    """
    The gradient-step budget and the constructor arguments of ``algo`` for ``env_id``.

    ``policy_kwargs`` may be a mapping or, as rl_zoo3 writes it, a string such as ``"dict(net_arch=[256, 256])"``;
    ``learning_rate`` may be rl_zoo3's ``"lin_3e-4"``. Such strings are parsed (:func:`parse_config_value`), not
    evaluated.

    :param algo: the algorithm's short name, as in ``sb3_coql.ALGORITHMS`` (the YAML file's name)
    :param env_id: the env id the entry is keyed by
    :param dataset: the dataset to train on; its ``per_dataset`` values (if the file has any) override the
        env's entry. ``None``: the entry's own dataset and values.
    :param config_dir: the folder of the ``<algo>.yml`` files
    :return: ``(n_timesteps, hyperparameters)`` without the run keys (``n_timesteps``, ``policy``, ``dataset``)
    :raises ValueError: on a configuration string of an unsupported form
    """
    entry = load_zoo_entry(algo, env_id, dataset, config_dir)
    n_timesteps = int(float(entry["n_timesteps"]))
    hyperparameters = {key: value for key, value in entry.items() if key not in RUN_KEYS}
    source = f"{Path(config_dir) / f'{algo}.yml'} ({env_id})"
    for key in (*EXPRESSION_KEYS, *SCHEDULE_KEYS):
        if isinstance(hyperparameters.get(key), str):
            hyperparameters[key] = parse_config_value(key, hyperparameters[key], source)
    return n_timesteps, hyperparameters
