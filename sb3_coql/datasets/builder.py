"""Builds D4RL-style Minari datasets (medium, medium-replay, expert, medium-expert) for any gymnasium env.

The recipe is D4RL's (Fu et al., 2020, https://arxiv.org/abs/2004.07219, Section 5 "gym locomotion"):

- ``expert``: rollouts of a fully trained policy (here: any saved SB3 model, e.g. the RL Zoo SAC agents);
- ``medium``: SAC trained online and stopped early once its evaluation return reaches about one third of the
  expert's, then rolled out;
- ``medium-replay``: the replay buffer of that SAC run, every transition it collected until it stopped, in order;
- ``medium-expert``: the medium and the expert datasets together.

Every dataset of one build stores the same ``ref_min_score`` (mean return of a uniformly random policy) and
``ref_max_score`` (mean return of the expert policy) in its Minari metadata, so ``minari.get_normalized_score``
gives D4RL's normalised score, and a ``sb3coql_build`` metadata entry with the seeds, the policy path, the SAC
steps and the returns actually reached.
"""

import copy
import json
import math
import re
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
import torch as th
import yaml
from minari.data_collector import EpisodeBuffer
from minari.storage import get_dataset_path
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import (
    EvalCallback,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import set_random_seed
from tqdm.auto import tqdm

NAMESPACE = "sb3coql"
QUALITIES: tuple[str, ...] = ("medium", "medium-replay", "expert", "medium-expert")
AUTHOR = "sb3-coql"
# D4RL stops the medium policy at about a third of the expert's return.
DEFAULT_TARGET_FRACTION = 1.0 / 3.0


@dataclass(frozen=True)
class DatasetSize:
    """How much each quality holds: steps of the rollout datasets and the cap on the medium SAC run."""

    expert_steps: int
    medium_steps: int
    max_sac_steps: int


# "quick" fits this project's 2-core CPU machine (about 15-20 min of SAC per MuJoCo env); "full" is D4RL's
# (1M steps per rollout dataset, so 2M for medium-expert; D4RL's SAC ran up to 1M steps).
SIZES: dict[str, DatasetSize] = {
    "quick": DatasetSize(expert_steps=50_000, medium_steps=50_000, max_sac_steps=80_000),
    "full": DatasetSize(expert_steps=1_000_000, medium_steps=1_000_000, max_sac_steps=1_000_000),
}

# Keys of an rl-zoo entry that describe the experiment rather than SAC's constructor.
_ZOO_EXPERIMENT_KEYS = {"n_timesteps", "policy", "n_envs", "callback", "env_wrapper", "frame_stack", "normalize"}
# Attributes saved in an old SB3 zip that are replaced on load: the schedules are cloudpickled functions
# of another Python, and the v3 envs' spaces were pickled from the dead ``gym`` package.
_EXPERT_LOAD_OVERRIDES: dict[str, Any] = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0}


def dataset_id_for(env_id: str, quality: str, name: str | None = None) -> str:
    """
    The Minari id of one quality: ``sb3coql/<name>/<quality>-v0``.

    :param env_id: gymnasium env id; ``name`` defaults to its name in lower case (``Hopper-v5`` -> ``hopper``)
    :param quality: one of ``QUALITIES``
    :param name: the env part of the id, to tell apart builds of two versions or variants of one env
    :return: e.g. ``sb3coql/hopper/medium-expert-v0``
    """
    if quality not in QUALITIES:
        raise ValueError(f"Unknown dataset quality {quality!r}. Fix: choose among {QUALITIES}.")
    name = name if name is not None else gym.spec(env_id).name.lower()
    if not re.fullmatch(r"[a-z0-9_-]+", name):
        raise ValueError(f"Dataset name {name!r} must use only a-z, 0-9, '_' and '-'. Fix: pass e.g. name='hopper'.")
    return f"{NAMESPACE}/{name}/{quality}-v0"


def zoo_sac_hyperparameters(env_id: str) -> tuple[dict[str, Any], str | None]:
    """
    SAC's hyperparameters for ``env_id`` from the RL Zoo (``rl_zoo3/hyperparams/sac.yml``).

    The zoo tunes per env version; a v5 env takes the entry of the newest other version of the same env
    (``Hopper-v5`` -> ``Hopper-v4``), as their dynamics and spaces match.

    :param env_id: gymnasium env id
    :return: ``(SAC keyword arguments, the zoo entry used)``, or ``({}, None)`` (SB3's defaults) when the zoo
        has no entry for the env
    """
    import rl_zoo3
    from rl_zoo3.utils import linear_schedule

    with open(Path(rl_zoo3.__file__).parent / "hyperparams" / "sac.yml") as file:
        zoo = yaml.safe_load(file)
    entry = env_id if env_id in zoo else None
    if entry is None:
        name = gym.spec(env_id).name
        versions = [key for key in zoo if re.fullmatch(rf"{re.escape(name)}-v\d+", key)]
        entry = max(versions, key=lambda key: int(key.rsplit("-v", 1)[1]), default=None)
    if entry is None:
        return {}, None
    hyperparams = {key: value for key, value in zoo[entry].items() if key not in _ZOO_EXPERIMENT_KEYS}
    if zoo[entry].get("normalize") or zoo[entry].get("env_wrapper") or zoo[entry].get("frame_stack"):
        raise ValueError(
            f"The RL Zoo trains SAC on {env_id} (entry {entry!r}) with observation normalisation or wrappers, "
            "which a dataset of the raw env cannot reproduce. Fix: pass sac_kwargs (--sac-kwargs) explicitly."
        )
    for key, value in hyperparams.items():
        if isinstance(value, str) and value.startswith("lin_"):
            hyperparams[key] = linear_schedule(value[len("lin_") :])
        elif key == "policy_kwargs" and isinstance(value, str):
            # rl-zoo writes policy_kwargs as Python expressions such as "dict(net_arch=[256, 256])".
            hyperparams[key] = eval(value, {"dict": dict, "nn": th.nn})  # rl_zoo3 evaluates them the same way
    return hyperparams, entry


def load_expert_policy(path: str | Path, env: gym.Env, algo: str = "sac") -> BaseAlgorithm:
    """
    Load a saved SB3 model to act in ``env``, whichever gym(nasium) version it was saved for.

    The observation and action spaces are taken from ``env`` (the RL Zoo's v3 agents pickled spaces of the
    old ``gym`` package) and the learning-rate schedules are replaced; the weights must still fit the env.

    :param path: the model's ``.zip``
    :param env: the env the policy will act in
    :param algo: the algorithm that saved it, as rl_zoo3 names them (``sac``, ``td3``, ``ppo``, ``tqc``, ...)
    :return: the loaded model
    """
    from rl_zoo3 import ALGOS

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"No expert policy at {path}. Fix: pass the path of a saved SB3 model (.zip), e.g. one of the RL Zoo's "
            "trained agents such as sac-Hopper-v3.zip."
        )
    if algo not in ALGOS:
        raise ValueError(f"Unknown algorithm {algo!r} for the expert policy. Fix: choose among {sorted(ALGOS)}.")
    custom_objects = {
        **_EXPERT_LOAD_OVERRIDES,
        "observation_space": env.observation_space,
        "action_space": env.action_space,
    }
    try:
        return ALGOS[algo].load(path, custom_objects=custom_objects, device="cpu")
    except RuntimeError as error:
        if "size mismatch" not in str(error):
            raise
        raise ValueError(
            f"The policy at {path} does not fit {env.spec.id if env.spec else env}: its weights were trained for "
            f"other observation or action shapes than the env's {env.observation_space} and {env.action_space} "
            f"({str(error).splitlines()[1].strip() if len(str(error).splitlines()) > 1 else error}). "
            "Fix: pass the policy trained for this env, or the env id the policy was trained on."
        ) from error


# A policy maps a batch of observations, shape (n, *obs_shape), to a batch of actions in the env's own bounds.
Policy = Callable[[np.ndarray], np.ndarray]
# Envs played side by side in the rollouts: one batched policy call serves them all, which is what costs on CPU.
DEFAULT_N_ROLLOUT_ENVS = 16


def sb3_policy(model: BaseAlgorithm, deterministic: bool) -> Policy:
    """``model`` as a batched observation -> action function."""

    def act(observations: np.ndarray) -> np.ndarray:
        return model.predict(observations, deterministic=deterministic)[0]

    return act


def random_policy(action_space: gym.spaces.Space, seed: int) -> Policy:
    """A uniformly random policy over ``action_space`` (D4RL's ``ref_min_score`` policy), seeded."""
    action_space = copy.deepcopy(action_space)
    action_space.seed(seed)
    return lambda observations: np.stack([action_space.sample() for _ in observations])


def episode_returns(env_id: str, policy: Policy, n_episodes: int, seed: int) -> np.ndarray:
    """
    Undiscounted returns of ``n_episodes`` episodes of ``policy`` played side by side, the i-th reset with
    ``seed + i``; torch's generator (SB3's stochastic policies) is seeded with ``seed`` first.
    """
    set_random_seed(seed)
    envs = [gym.make(env_id) for _ in range(n_episodes)]
    observations = [env.reset(seed=seed + episode)[0] for episode, env in enumerate(envs)]
    returns = np.zeros(n_episodes)
    running = list(range(n_episodes))
    while running:
        actions = policy(np.stack([observations[episode] for episode in running]))
        still_running = []
        for episode, action in zip(running, actions, strict=True):
            observations[episode], reward, terminated, truncated, _ = envs[episode].step(action)
            returns[episode] += float(reward)
            if not (terminated or truncated):
                still_running.append(episode)
        running = still_running
    for env in envs:
        env.close()
    return returns


def rollout_episodes(
    env_id: str,
    policy: Policy,
    n_steps: int,
    seed: int,
    n_envs: int = DEFAULT_N_ROLLOUT_ENVS,
    progress_bar: bool = False,
    description: str = "",
) -> list[EpisodeBuffer]:
    """
    Exactly ``n_steps`` transitions of ``policy`` in ``env_id``, cut into episodes.

    ``n_envs`` copies of the env play side by side; each finished episode is stored and its env starts the
    next one. The episodes still running when the budget is spent are cut there and marked truncated, as D4RL
    cuts its 1M-step datasets (a truncation is a time limit: the value is bootstrapped there, never treated as
    a terminal state).

    :param env_id: gymnasium env id
    :param policy: batched observations -> actions
    :param n_steps: transitions to record
    :param seed: seeds the episode resets (one seed per episode, stored in the episode) and torch's sampling
    :param n_envs: envs played side by side
    :param progress_bar: show a tqdm progress bar
    :param description: the progress bar's label
    :return: the episodes, in the order they ended (the cut ones last)
    """
    if n_steps < 1 or n_envs < 1:
        raise ValueError(
            f"n_steps and n_envs must be at least 1, got {n_steps} and {n_envs}. Fix: pass positive numbers."
        )
    set_random_seed(seed)  # the stochastic SB3 policies sample with torch's global generator
    reset_seeds = iter(np.random.SeedSequence(seed).generate_state(n_steps + n_envs).tolist())
    envs = [gym.make(env_id) for _ in range(min(n_envs, n_steps))]

    def new_episode(env: gym.Env) -> EpisodeBuffer:
        episode_seed = next(reset_seeds)
        observation, _ = env.reset(seed=episode_seed)
        return EpisodeBuffer(seed=episode_seed, observations=[observation], actions=[])

    running = [new_episode(env) for env in envs]
    episodes: list[EpisodeBuffer] = []
    steps = 0
    with tqdm(total=n_steps, desc=description, disable=not progress_bar, mininterval=5.0) as bar:
        while steps < n_steps:
            # Near the end of the budget only the first envs step, so that exactly n_steps are recorded.
            active = range(min(len(envs), n_steps - steps))
            actions = policy(np.stack([running[index].observations[-1] for index in active]))
            for index, action in zip(active, actions, strict=True):
                observation, reward, terminated, truncated, _ = envs[index].step(action)
                episode = running[index]
                episode.observations.append(observation)
                episode.actions.append(action)
                episode.rewards.append(float(reward))
                episode.terminations.append(bool(terminated))
                episode.truncations.append(bool(truncated))
                if terminated or truncated:
                    episodes.append(episode)
                    running[index] = new_episode(envs[index])
            steps += len(active)
            bar.update(len(active))
    for episode in running:
        if episode.actions:
            episode.truncations[-1] = True
            episodes.append(episode)
    for env in envs:
        env.close()
    return [
        EpisodeBuffer(
            seed=episode.seed,
            observations=np.asarray(episode.observations),
            actions=np.asarray(episode.actions),
            rewards=episode.rewards,
            terminations=episode.terminations,
            truncations=episode.truncations,
        )
        for episode in episodes
    ]


def replay_buffer_episodes(model: SAC) -> tuple[list[EpisodeBuffer], bool]:
    """
    Every transition of an off-policy model's replay buffer, in the order it was collected, cut into episodes
    at terminations and truncations (D4RL's ``medium-replay``).

    When a callback stopped training (the early stop at the target), SB3 returns before storing that last
    step's transition, so the buffer holds one transition less than ``model.num_timesteps``.

    :param model: an SB3 off-policy model with one env and a buffer that never wrapped around
    :return: ``(episodes, last_cut)``: the episodes, and whether the last one was still running when training
        stopped (it is kept, marked truncated)
    """
    buffer = model.replay_buffer
    if not isinstance(buffer, ReplayBuffer) or buffer.optimize_memory_usage or buffer.n_envs != 1:
        raise ValueError(
            "medium-replay needs SB3's plain ReplayBuffer of one env without optimize_memory_usage. "
            "Fix: remove replay_buffer_class / optimize_memory_usage / n_envs from sac_kwargs."
        )
    if model.num_timesteps > buffer.buffer_size:
        raise ValueError(
            f"The replay buffer ({buffer.buffer_size} transitions) wrapped around, so its oldest transitions are "
            "lost. Fix: give SAC a buffer_size of at least the number of training steps."
        )
    size = buffer.buffer_size if buffer.full else buffer.pos
    observations = buffer.observations[:size, 0]
    next_observations = buffer.next_observations[:size, 0]
    # SAC stores actions rescaled to [-1, 1]; the dataset holds the actions the env received.
    actions = model.policy.unscale_action(buffer.actions[:size, 0]).astype(buffer.actions.dtype)
    rewards = buffer.rewards[:size, 0]
    dones = buffer.dones[:size, 0].astype(bool)
    timeouts = buffer.timeouts[:size, 0].astype(bool)
    ends = np.flatnonzero(dones).tolist()
    last_cut = not ends or ends[-1] != size - 1
    if last_cut:
        ends.append(size - 1)
    episodes, start = [], 0
    for end in ends:
        steps = slice(start, end + 1)
        if not np.array_equal(observations[start + 1 : end + 1], next_observations[start:end]):
            raise RuntimeError(f"Replay buffer transitions {start}..{end} do not chain into one episode.")
        truncations = timeouts[steps].copy()
        terminations = dones[steps] & ~truncations
        truncations[-1] |= not terminations[-1]  # the episode still running when training stopped
        episodes.append(
            EpisodeBuffer(
                observations=np.concatenate([observations[steps], next_observations[end : end + 1]]),
                actions=actions[steps],
                rewards=rewards[steps].astype(np.float64).tolist(),
                terminations=terminations.tolist(),
                truncations=truncations.tolist(),
            )
        )
        start = end + 1
    return episodes, last_cut


@dataclass
class MediumRun:
    """The SAC run behind ``medium`` and ``medium-replay``, as recorded in their metadata."""

    model: SAC
    steps: int
    target_return: float
    reached_return: float
    target_reached: bool
    hyperparameters: dict[str, Any]
    zoo_entry: str | None
    wall_time_s: float


def train_medium_policy(
    env_id: str,
    target_return: float,
    max_steps: int,
    seed: int = 0,
    eval_freq: int = 5_000,
    n_eval_episodes: int = 5,
    deterministic: bool = False,
    sac_kwargs: Mapping[str, Any] | None = None,
    progress_bar: bool = False,
    verbose: int = 0,
) -> MediumRun:
    """
    Train SAC on ``env_id`` until its evaluation return reaches ``target_return`` (or ``max_steps``).

    Evaluation (SB3's ``EvalCallback`` with ``StopTrainingOnRewardThreshold``) runs every ``eval_freq`` steps,
    with the same ``deterministic`` flag as the medium rollouts, so the target is met by the policy that plays
    the data. A run that ends at ``max_steps`` below the target warns and records the return it reached.

    :param env_id: gymnasium env id
    :param target_return: mean evaluation return at which training stops
    :param max_steps: cap on SAC's environment steps
    :param seed: seeds SAC, its env and the evaluation env
    :param eval_freq: environment steps between evaluations
    :param n_eval_episodes: episodes per evaluation
    :param deterministic: evaluate with the mean action instead of sampling
    :param sac_kwargs: SAC keyword arguments; default the RL Zoo's for the env (``zoo_sac_hyperparameters``),
        and these update them. ``buffer_size`` is always ``max_steps`` so the whole run is kept for medium-replay.
    :param progress_bar: SB3's progress bar
    :param verbose: SB3 verbosity
    :return: the trained model and what was reached
    """
    hyperparameters, zoo_entry = zoo_sac_hyperparameters(env_id)
    hyperparameters.update(sac_kwargs or {})
    hyperparameters["buffer_size"] = max_steps
    hyperparameters.setdefault("policy", "MlpPolicy")
    train_env = Monitor(gym.make(env_id))
    # One env per evaluation episode, so that evaluate_policy plays them in one batch.
    eval_env = make_vec_env(env_id, n_envs=n_eval_episodes, seed=seed + 1)
    model = SAC(env=train_env, seed=seed, verbose=verbose, device="cpu", **hyperparameters)
    stop = StopTrainingOnRewardThreshold(reward_threshold=target_return, verbose=verbose)
    evaluation = EvalCallback(
        eval_env,
        callback_on_new_best=stop,
        eval_freq=eval_freq,
        n_eval_episodes=n_eval_episodes,
        deterministic=deterministic,
        verbose=verbose,
    )
    start = time.perf_counter()
    model.learn(total_timesteps=max_steps, callback=evaluation, progress_bar=progress_bar)
    wall_time = time.perf_counter() - start
    if evaluation.n_calls % eval_freq == 0:
        reached = float(evaluation.last_mean_reward)  # evaluated at the last step (the stop, or the cap)
    else:  # the cap fell between two evaluations: measure the policy that will play the data
        reached, _ = evaluate_policy(model, eval_env, n_eval_episodes=n_eval_episodes, deterministic=deterministic)
    target_reached = bool(reached >= target_return)
    if not target_reached:
        warnings.warn(
            f"SAC on {env_id} stopped at its cap of {max_steps} steps with an evaluation return of {reached:.1f}, "
            f"below the medium target {target_return:.1f}; the medium datasets come from this weaker policy and "
            "record it in their metadata. Fix: raise max_sac_steps (--max-sac-steps) or lower the target.",
            stacklevel=2,
        )
    recorded = {
        key: value if isinstance(value, (int, float, str, bool, type(None))) else repr(value)
        for key, value in hyperparameters.items()
    }
    return MediumRun(
        model=model,
        steps=int(model.num_timesteps),
        target_return=float(target_return),
        reached_return=float(reached),
        target_reached=target_reached,
        hyperparameters=recorded,
        zoo_entry=zoo_entry,
        wall_time_s=wall_time,
    )


def summarize_dataset(dataset: minari.MinariDataset) -> dict[str, float]:
    """
    Size and returns of a dataset. Returns are over its complete episodes (those that ended by a termination
    or at the env's time limit), as an episode cut by the step budget or by the end of training has only a
    partial return; all episodes count when none is complete.

    :param dataset: a Minari dataset with an env spec
    :return: ``episodes``, ``steps``, ``complete_episodes`` and ``return_{mean,std,min,max}``
    """
    episodes = list(dataset.iterate_episodes())
    time_limit = dataset.spec.env_spec.max_episode_steps if dataset.spec.env_spec is not None else None
    complete = [
        episode for episode in episodes if episode.terminations[-1] or len(episode.rewards) == time_limit
    ] or episodes
    returns = np.array([float(np.sum(episode.rewards)) for episode in complete])
    return {
        "episodes": len(episodes),
        "steps": int(sum(len(episode.rewards) for episode in episodes)),
        "complete_episodes": len(complete),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
    }


def _write_dataset(
    dataset_id: str,
    env_id: str,
    episodes: list[EpisodeBuffer],
    algorithm_name: str,
    description: str,
    scores: Mapping[str, Any],
    build_info: Mapping[str, Any],
) -> minari.MinariDataset:
    with warnings.catch_warnings():
        # Minari asks for a contact email and a versioned code link, which a locally built dataset has not.
        warnings.filterwarnings("ignore", message="`(code_permalink|author_email)` is set to None")
        dataset = minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=episodes,
            env=env_id,
            eval_env=env_id,
            algorithm_name=algorithm_name,
            author=AUTHOR,
            description=description,
            ref_min_score=scores["ref_min_score"],
            ref_max_score=scores["ref_max_score"],
            num_episodes_average_score=scores["num_episodes_average_score"],
        )
    dataset.storage.update_metadata({"sb3coql_build": dict(build_info)})
    return dataset


def build_d4rl_datasets(
    env_id: str,
    expert_policy: str | Path,
    qualities: Sequence[str] = QUALITIES,
    name: str | None = None,
    size: str | DatasetSize = "quick",
    expert_steps: int | None = None,
    medium_steps: int | None = None,
    max_sac_steps: int | None = None,
    target_return: float | None = None,
    target_fraction: float = DEFAULT_TARGET_FRACTION,
    eval_freq: int = 5_000,
    n_eval_episodes: int = 5,
    n_reference_episodes: int = 10,
    n_rollout_envs: int = DEFAULT_N_ROLLOUT_ENVS,
    expert_algo: str = "sac",
    deterministic: bool = False,
    sac_kwargs: Mapping[str, Any] | None = None,
    seed: int = 0,
    overwrite: bool = False,
    progress_bar: bool = True,
    verbose: int = 0,
) -> tuple[dict[str, minari.MinariDataset], dict[str, Any]]:
    """
    Build D4RL-style datasets of ``env_id`` into the local Minari storage (``MINARI_DATASETS_PATH``).

    :param env_id: any gymnasium env id with Box spaces, e.g. ``Hopper-v5``
    :param expert_policy: path of a saved SB3 model that plays ``env_id`` well (the ``expert`` data and
        ``ref_max_score``)
    :param qualities: which of ``QUALITIES`` to build (medium-expert needs, and builds, medium and expert)
    :param name: env part of the ids (default the env's name in lower case): ``sb3coql/<name>/<quality>-v0``
    :param size: ``"quick"`` or ``"full"`` (D4RL's 1M steps per dataset), or a ``DatasetSize``
    :param expert_steps: transitions of ``expert`` (overrides ``size``)
    :param medium_steps: transitions of ``medium`` (overrides ``size``)
    :param max_sac_steps: cap on the medium SAC run's env steps (overrides ``size``)
    :param target_return: evaluation return at which SAC stops (default ``target_fraction`` of the way from
        the random policy's return to the expert's, D4RL's "one third of expert")
    :param target_fraction: see ``target_return``
    :param eval_freq: SAC env steps between evaluations
    :param n_eval_episodes: episodes per SAC evaluation
    :param n_reference_episodes: episodes averaged into ``ref_min_score`` and ``ref_max_score``
    :param n_rollout_envs: envs played side by side in the rollouts (one batched policy call per step)
    :param expert_algo: algorithm of the saved expert, as rl_zoo3 names them
    :param deterministic: roll out (and evaluate) with mean actions instead of sampling them; D4RL samples
    :param sac_kwargs: SAC hyperparameters on top of the RL Zoo's for the env
    :param seed: seeds everything: reference episodes ``seed``, expert rollouts ``seed + 1``, SAC ``seed + 2``,
        medium rollouts ``seed + 3``
    :param overwrite: replace datasets of the same ids; without it an existing id is an error
    :param progress_bar: show progress bars
    :param verbose: SB3 verbosity of the SAC run
    :return: ``(datasets by quality, summary)``; the summary holds sizes, returns, reference scores and times
    """
    unknown = sorted(set(qualities) - set(QUALITIES))
    if unknown or not qualities:
        raise ValueError(
            f"Unknown or no dataset qualities {unknown or list(qualities)}. Fix: choose among {QUALITIES}."
        )
    if isinstance(size, str):
        if size not in SIZES:
            raise ValueError(f"Unknown size {size!r}. Fix: choose among {sorted(SIZES)} or pass a DatasetSize.")
        size = SIZES[size]
    expert_steps = size.expert_steps if expert_steps is None else expert_steps
    medium_steps = size.medium_steps if medium_steps is None else medium_steps
    max_sac_steps = size.max_sac_steps if max_sac_steps is None else max_sac_steps
    for label, value in (
        ("expert_steps", expert_steps),
        ("medium_steps", medium_steps),
        ("max_sac_steps", max_sac_steps),
        ("eval_freq", eval_freq),
        ("n_eval_episodes", n_eval_episodes),
        ("n_reference_episodes", n_reference_episodes),
        ("n_rollout_envs", n_rollout_envs),
    ):
        if value < 1:
            raise ValueError(f"{label} must be at least 1, got {value}. Fix: pass a positive number.")
    if not 0.0 < target_fraction <= 1.0:
        raise ValueError(f"target_fraction must lie in (0, 1], got {target_fraction}. Fix: D4RL uses 1/3.")

    requested = [quality for quality in QUALITIES if quality in qualities]
    needed = set(requested) | ({"medium", "expert"} if "medium-expert" in requested else set())
    ids = {quality: dataset_id_for(env_id, quality, name) for quality in QUALITIES}
    existing = [ids[quality] for quality in sorted(needed) if get_dataset_path(ids[quality]).exists()]
    if existing and not overwrite:
        raise FileExistsError(
            f"Datasets {existing} already exist in {get_dataset_path()}. Fix: pass overwrite=True (--overwrite) "
            "to rebuild them, or another name (--name)."
        )
    env = gym.make(env_id)
    if not isinstance(env.observation_space, gym.spaces.Box) or not isinstance(env.action_space, gym.spaces.Box):
        raise TypeError(
            f"{env_id} has spaces {env.observation_space} and {env.action_space}; the builder trains SAC, which "
            "needs Box observations and actions. Fix: flatten the env's spaces with a wrapper registered as a new id."
        )
    expert = load_expert_policy(expert_policy, env, expert_algo)
    env.close()
    for dataset_id in existing:
        minari.delete_dataset(dataset_id)

    build_start = time.perf_counter()
    random_returns = episode_returns(env_id, random_policy(expert.action_space, seed), n_reference_episodes, seed)
    expert_returns = episode_returns(env_id, sb3_policy(expert, deterministic), n_reference_episodes, seed)
    scores = {
        "ref_min_score": float(random_returns.mean()),
        "ref_max_score": float(expert_returns.mean()),
        "num_episodes_average_score": n_reference_episodes,
    }
    common = {
        "env_id": env_id,
        "seed": seed,
        "deterministic_actions": deterministic,
        "expert_policy_path": str(Path(expert_policy).resolve()),
        "expert_algo": expert_algo,
        "n_reference_episodes": n_reference_episodes,
        "n_rollout_envs": n_rollout_envs,
        "ref_min_score": scores["ref_min_score"],
        "ref_max_score": scores["ref_max_score"],
        "ref_max_score_std": float(expert_returns.std()),
    }
    summary: dict[str, Any] = {**common, "datasets": {}}
    datasets: dict[str, minari.MinariDataset] = {}
    mode = "mean actions" if deterministic else "sampled actions"

    if "expert" in needed:
        episodes = rollout_episodes(
            env_id,
            sb3_policy(expert, deterministic),
            expert_steps,
            seed + 1,
            n_rollout_envs,
            progress_bar,
            ids["expert"],
        )
        datasets["expert"] = _write_dataset(
            ids["expert"],
            env_id,
            episodes,
            f"{type(expert).__name__} expert ({Path(expert_policy).name})",
            f"D4RL-style expert data of {env_id}: {expert_steps} steps of the saved {type(expert).__name__} policy "
            f"{Path(expert_policy).name} ({mode}). Built by sb3-coql, not D4RL's data.",
            scores,
            {**common, "quality": "expert", "rollout_seed": seed + 1, "n_steps": expert_steps},
        )

    if needed & {"medium", "medium-replay"}:
        if target_return is None:
            target_return = scores["ref_min_score"] + target_fraction * (
                scores["ref_max_score"] - scores["ref_min_score"]
            )
        run = train_medium_policy(
            env_id,
            target_return,
            max_sac_steps,
            seed + 2,
            eval_freq,
            n_eval_episodes,
            deterministic,
            sac_kwargs,
            progress_bar,
            verbose,
        )
        sac_info = {
            "sac_seed": seed + 2,
            "sac_steps": run.steps,
            "sac_max_steps": max_sac_steps,
            "sac_target_return": run.target_return,
            "sac_reached_return": run.reached_return,
            "sac_target_reached": run.target_reached,
            "sac_eval_freq": eval_freq,
            "sac_n_eval_episodes": n_eval_episodes,
            "sac_hyperparameters": run.hyperparameters,
            "sac_zoo_entry": run.zoo_entry,
            "sac_wall_time_s": run.wall_time_s,
        }
        summary.update(sac_info)
        stopped = (
            f"stopped at {run.steps} steps on reaching an evaluation return of {run.reached_return:.1f} "
            f"(target {run.target_return:.1f})"
            if run.target_reached
            else f"capped at {run.steps} steps with an evaluation return of {run.reached_return:.1f}, below "
            f"the target {run.target_return:.1f}"
        )
        if "medium-replay" in needed:
            episodes, last_cut = replay_buffer_episodes(run.model)
            datasets["medium-replay"] = _write_dataset(
                ids["medium-replay"],
                env_id,
                episodes,
                "SAC replay buffer",
                f"D4RL-style medium-replay data of {env_id}: every transition of the replay buffer of a SAC run "
                f"(RL Zoo hyperparameters) {stopped}, in the order collected. Built by sb3-coql, not D4RL's data.",
                scores,
                {**common, **sac_info, "quality": "medium-replay", "last_episode_cut": last_cut},
            )
        if "medium" in needed:
            episodes = rollout_episodes(
                env_id,
                sb3_policy(run.model, deterministic),
                medium_steps,
                seed + 3,
                n_rollout_envs,
                progress_bar,
                ids["medium"],
            )
            datasets["medium"] = _write_dataset(
                ids["medium"],
                env_id,
                episodes,
                "SAC medium (early stopped)",
                f"D4RL-style medium data of {env_id}: {medium_steps} steps ({mode}) of a SAC policy {stopped}. "
                "Built by sb3-coql, not D4RL's data.",
                scores,
                {**common, **sac_info, "quality": "medium", "rollout_seed": seed + 3, "n_steps": medium_steps},
            )

    if "medium-expert" in needed:
        combined = minari.combine_datasets([datasets["medium"], datasets["expert"]], ids["medium-expert"])
        combined.storage.update_metadata(
            {
                "eval_env_spec": gym.spec(env_id).to_json(),
                "algorithm_name": "SAC medium (early stopped) + expert",
                "author": {AUTHOR},
                "description": f"D4RL-style medium-expert data of {env_id}: {ids['medium']} followed by "
                f"{ids['expert']}. Built by sb3-coql, not D4RL's data.",
                **scores,
                "sb3coql_build": {
                    **common,
                    **sac_info,
                    "quality": "medium-expert",
                    "medium_rollout_seed": seed + 3,
                    "medium_n_steps": medium_steps,
                    "expert_rollout_seed": seed + 1,
                    "expert_n_steps": expert_steps,
                },
            }
        )
        datasets["medium-expert"] = minari.load_dataset(ids["medium-expert"])

    for quality in requested:
        summary["datasets"][ids[quality]] = summarize_dataset(datasets[quality])
    summary["build_wall_time_s"] = time.perf_counter() - build_start
    return {quality: datasets[quality] for quality in requested}, summary


def write_summary(summary: Mapping[str, Any], json_path: str | Path) -> None:
    """
    Merge one build's summary into ``json_path`` (keyed by env id) and write the same as a Markdown table
    beside it (``.md``).

    :param summary: the summary returned by ``build_d4rl_datasets`` (stamped with today's date unless it has one)
    :param json_path: the JSON file, created if missing
    """
    json_path = Path(json_path)
    builds = json.loads(json_path.read_text()) if json_path.exists() else {}
    builds[summary["env_id"]] = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), **summary}
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(builds, indent=2, default=str) + "\n")
    lines = [
        "# D4RL-style datasets built by sb3-coql",
        "",
        (
            "Our own datasets (`python -m sb3_coql.datasets build`), not D4RL's. Returns are undiscounted, over "
            "the complete episodes (ended by a termination or the time limit; the few cut by the step budget or "
            "the end of SAC training are left out of the returns, not of the data)."
        ),
        "",
        "| dataset | episodes (complete) | steps | return mean ± std | normalised | ref min / max | SAC steps "
        + "(target → reached) |",
        "|---|---|---|---|---|---|---|",
    ]
    for env_id, build in builds.items():
        span = build["ref_max_score"] - build["ref_min_score"]
        sac = (
            f"{build['sac_steps']} ({build['sac_target_return']:.0f} → {build['sac_reached_return']:.0f}"
            f"{'' if build['sac_target_reached'] else ', target not reached'})"
            if "sac_steps" in build
            else "-"
        )
        for dataset_id, stats in build["datasets"].items():
            normalised = 100 * (stats["return_mean"] - build["ref_min_score"]) / span if span else math.nan
            lines.append(
                f"| `{dataset_id}` | {stats['episodes']} ({stats['complete_episodes']}) | {stats['steps']} | "
                f"{stats['return_mean']:.1f} ± {stats['return_std']:.1f} | {normalised:.1f} | {build['ref_min_score']:.1f} / "
                f"{build['ref_max_score']:.1f} | {sac} |"
            )
    lines += [
        "",
        "| env | date | seed | build wall time (s) | SAC wall time (s) | expert policy |",
        "|---|---|---|---|---|---|",
    ]
    for env_id, build in builds.items():
        lines.append(
            f"| {env_id} | {build['date']} | {build['seed']} | {build['build_wall_time_s']:.0f} | "
            f"{build.get('sac_wall_time_s', float('nan')):.0f} | `{Path(build['expert_policy_path']).name}` |"
        )
    json_path.with_suffix(".md").write_text("\n".join(lines) + "\n")
