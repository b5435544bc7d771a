"""
Builds the four navigation datasets of the paper (opt, noisy, slow, slow-noisy) as local Minari datasets, in two
versions: ``navigation/<name>-v1`` recorded in ``sb3_coql/Navigation-v0`` (the goal disc leaves the optimum no
slack) and ``navigation/<name>-v2`` in ``sb3_coql/Navigation-v1`` (half a step of slack, the same optimum).
"""

import functools
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace

import gymnasium as gym
import minari
import numpy as np

from sb3_coql.datasets.registry import register_dataset_builder, retire_dataset_id, staged_dataset_build
from sb3_coql.envs import NAVIGATION_ENV_ID, NAVIGATION_V1_ENV_ID
from sb3_coql.envs.navigation import NavigationDemonstrator

# Std of the Gaussian noise added to each component of every demonstrator action (actions lie in [-1, 1]).
# With SLIT_WIDTH this makes the noisy demonstrator fail about 12% of its episodes (7% when slowed; seed 0, 200
# episodes), always by hitting the wall, mostly at a slit's edge, and take 40 steps on average instead of 26.
ACTION_NOISE_STD = 0.9
# Speeds of the slow datasets, one drawn per episode, scaling the demonstrator's actions.
SLOW_SPEEDS = (0.2, 0.4, 0.6, 0.8, 1.0)
DEFAULT_N_EPISODES = 200
# Episodes of the uniform random policy averaged into ``ref_min_score``.
N_REFERENCE_EPISODES = 100
REFERENCE_SEED = 0
AUTHOR = "sb3-coql"

NAVIGATION_OPT = "navigation/opt-v1"
NAVIGATION_NOISY = "navigation/noisy-v1"
NAVIGATION_SLOW = "navigation/slow-v1"
NAVIGATION_SLOW_NOISY = "navigation/slow-noisy-v1"


@dataclass(frozen=True)
class _DatasetSpec:
    """How the demonstrations of one dataset are perturbed."""

    noisy: bool
    slow: bool
    description: str
    # The env the episodes are recorded in, and that policies trained on them are evaluated in.
    env_id: str = NAVIGATION_ENV_ID


_SPECS: dict[str, _DatasetSpec] = {
    NAVIGATION_OPT: _DatasetSpec(
        noisy=False,
        slow=False,
        description="Optimal demonstrations: the scripted demonstrator goes through one of the two slits, "
        "drawn per episode, at the action box's full speed, in the fewest steps any policy can take.",
    ),
    NAVIGATION_NOISY: _DatasetSpec(
        noisy=True,
        slow=False,
        description=f"The optimal demonstrator with Gaussian noise (std {ACTION_NOISE_STD}) added to every action, "
        "then clipped to the action box.",
    ),
    NAVIGATION_SLOW: _DatasetSpec(
        noisy=False,
        slow=True,
        description=f"The optimal demonstrator with its actions scaled by a speed drawn from {SLOW_SPEEDS} "
        "at the start of each episode.",
    ),
    NAVIGATION_SLOW_NOISY: _DatasetSpec(
        noisy=True,
        slow=True,
        description=f"The noisy demonstrator (noise std {ACTION_NOISE_STD}) with its actions scaled by a speed "
        f"drawn from {SLOW_SPEEDS} at the start of each episode.",
    ),
}

NAVIGATION_DATASET_IDS: tuple[str, ...] = tuple(_SPECS)
# The same four datasets recorded in version 1 of the env, whose goal disc leaves a policy half a step of slack.
NAVIGATION_V2_DATASET_IDS: tuple[str, ...] = tuple(dataset_id.replace("-v1", "-v2") for dataset_id in _SPECS)
_SPECS.update(
    {
        v2_id: replace(
            spec, description=f"{spec.description} Recorded in {NAVIGATION_V1_ENV_ID}.", env_id=NAVIGATION_V1_ENV_ID
        )
        for v2_id, spec in zip(NAVIGATION_V2_DATASET_IDS, list(_SPECS.values()), strict=True)
    }
)


def navigation_env_id(dataset_id: str) -> str:
    """
    The env a navigation dataset was recorded in, which its policies are evaluated in.

    :param dataset_id: one of ``NAVIGATION_DATASET_IDS`` or ``NAVIGATION_V2_DATASET_IDS``
    :raises ValueError: for any other id
    """
    if dataset_id not in _SPECS:
        known = NAVIGATION_DATASET_IDS + NAVIGATION_V2_DATASET_IDS
        raise ValueError(f"Unknown navigation dataset {dataset_id!r}; choose one of {known}")
    return _SPECS[dataset_id].env_id


def _rollout_return(env: gym.Env, policy: Callable[[np.ndarray], np.ndarray], seed: int) -> float:
    """Undiscounted return of one episode of ``policy`` (observation -> action) from ``env.reset(seed=seed)``."""
    observation, _ = env.reset(seed=seed)
    episode_return, done = 0.0, False
    while not done:
        observation, reward, terminated, truncated, _ = env.step(policy(observation))
        episode_return += float(reward)
        done = terminated or truncated
    return episode_return


@functools.cache
def reference_scores(env_id: str = NAVIGATION_ENV_ID) -> tuple[float, float]:
    """
    Returns used by ``minari.get_normalized_score``, the same for every navigation dataset of one env version so
    that their normalized scores compare (computed once per process).

    :param env_id: the env version the datasets are recorded in
    :return: ``(ref_min_score, ref_max_score)``: the mean return of a uniform random policy over
        ``N_REFERENCE_EPISODES`` episodes (seeded with ``REFERENCE_SEED``), and the return of the noiseless
        full-speed demonstrator (deterministic, and the same through either slit by symmetry)
    """
    env = gym.make(env_id)
    action_rng = np.random.default_rng(REFERENCE_SEED)
    action_low, action_high = env.action_space.low, env.action_space.high

    def random_policy(_: np.ndarray) -> np.ndarray:
        return action_rng.uniform(action_low, action_high).astype(np.float32)

    random_returns = [_rollout_return(env, random_policy, REFERENCE_SEED + i) for i in range(N_REFERENCE_EPISODES)]
    ref_min = float(np.mean(random_returns))
    demonstrator = NavigationDemonstrator()
    demonstrator.reset(slit=0)
    ref_max = _rollout_return(env, demonstrator, REFERENCE_SEED)
    env.close()
    return ref_min, ref_max


def build_navigation_dataset(
    dataset_id: str, n_episodes: int = DEFAULT_N_EPISODES, seed: int = 0
) -> minari.MinariDataset:
    """
    Collect ``n_episodes`` demonstrations into the local Minari dataset ``dataset_id``.

    An existing local dataset of that id is replaced, so the result always matches ``(n_episodes, seed)``; the old
    one stays until the new one is whole, and a build killed midway leaves no dataset under the id
    (``staged_dataset_build``). The same arguments give identical arrays.

    :param dataset_id: one of ``NAVIGATION_DATASET_IDS`` or ``NAVIGATION_V2_DATASET_IDS``
    :param n_episodes: number of episodes to record
    :param seed: seeds the episode resets, the slit choices, the action noise and the speeds
    :return: the stored dataset, with ``info["is_success"]`` and ``info["collision"]`` recorded at every step
    """
    env_id = navigation_env_id(dataset_id)
    spec = _SPECS[dataset_id]

    # Independent streams, so that e.g. the noisy and the opt datasets of one seed share their slit choices.
    reset_seq, slit_seq, noise_seq, speed_seq = np.random.SeedSequence(seed).spawn(4)
    reset_seeds = reset_seq.generate_state(n_episodes).tolist()
    demonstrator = NavigationDemonstrator(seed=slit_seq)
    noise_rng = np.random.default_rng(noise_seq)
    speed_rng = np.random.default_rng(speed_seq)

    ref_min_score, ref_max_score = reference_scores(env_id)
    # The collector keeps its episodes in a temporary folder of MINARI_DATASETS_PATH: made inside the staging root,
    # a killed build leaves it there too, never among the datasets.
    with staged_dataset_build(dataset_id, replace=True):
        collector = minari.DataCollector(gym.make(env_id), record_infos=True)
        low, high = collector.action_space.low, collector.action_space.high
        for episode in range(n_episodes):
            observation, _ = collector.reset(seed=reset_seeds[episode])
            demonstrator.reset()
            speed = float(speed_rng.choice(SLOW_SPEEDS)) if spec.slow else 1.0
            done = False
            while not done:
                action = demonstrator(observation)
                if spec.noisy:
                    action = np.clip(action + noise_rng.normal(0.0, ACTION_NOISE_STD, size=action.shape), low, high)
                action = (speed * action).astype(np.float32)
                observation, _, terminated, truncated, _ = collector.step(action)
                done = terminated or truncated

        algorithm_name = " + ".join(
            ["NavigationDemonstrator"] + ["Gaussian action noise"] * spec.noisy + ["per-episode speed"] * spec.slow
        )
        with warnings.catch_warnings():
            # Minari asks for a contact email and a versioned code link, which a locally built dataset has not.
            warnings.filterwarnings("ignore", message="`(code_permalink|author_email)` is set to None")
            collector.create_dataset(
                dataset_id=dataset_id,
                algorithm_name=algorithm_name,
                eval_env=env_id,
                ref_min_score=ref_min_score,
                ref_max_score=ref_max_score,
                num_episodes_average_score=N_REFERENCE_EPISODES,
                description=spec.description,
                author=AUTHOR,
            )
        collector.close()
    return minari.load_dataset(dataset_id)


def summarize_navigation_dataset(dataset: minari.MinariDataset) -> dict[str, float]:
    """
    Success rate, collision rate, mean return and mean length over the episodes of a navigation dataset.

    :param dataset: a dataset recorded with ``info["is_success"]`` and ``info["collision"]``
    :return: ``{"success_rate", "collision_rate", "mean_return", "mean_length"}``
    """
    episodes = list(dataset.iterate_episodes())
    return {
        "success_rate": float(np.mean([episode.infos["is_success"][-1] for episode in episodes])),
        "collision_rate": float(np.mean([episode.infos["collision"][-1] for episode in episodes])),
        "mean_return": float(np.mean([episode.rewards.sum() for episode in episodes])),
        "mean_length": float(np.mean([len(episode) for episode in episodes])),
    }


for _dataset_id in NAVIGATION_DATASET_IDS + NAVIGATION_V2_DATASET_IDS:
    register_dataset_builder(_dataset_id, functools.partial(build_navigation_dataset, _dataset_id))
for _dataset_id in NAVIGATION_DATASET_IDS:
    retire_dataset_id(
        _dataset_id.replace("-v1", "-v0"),
        _dataset_id,
        "its demonstrator took unit-length steps, 33 per episode, which a policy using the action box's diagonals "
        "beats; v1's takes the shortest possible episodes, 26 steps",
    )


if __name__ == "__main__":
    for _dataset_id in NAVIGATION_DATASET_IDS + NAVIGATION_V2_DATASET_IDS:
        summary = summarize_navigation_dataset(build_navigation_dataset(_dataset_id))
        print(_dataset_id, {key: round(value, 3) for key, value in summary.items()})
