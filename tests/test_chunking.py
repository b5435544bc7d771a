"""
Action chunking (Section 4.3): H-step windows and their backup (Eq. 12), and chunked execution in predict (one
action per call, replanning every n_action_steps calls or at an episode start). Every chunked algorithm's case
(CoQL, IDQL, DiffusionBC) also runs the shared suite (tests/test_algorithms.py): learning, save/load from a
half-executed chunk, callbacks...
"""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_coql  # noqa: F401  (registers the environments)
from sb3_coql import CoQL, DiffusionBC
from sb3_coql.common.buffers import OfflineReplayBuffer
from sb3_coql.datasets.loading import load_offline_data
from sb3_coql.envs import NAVIGATION_ENV_ID
from tests.algorithm_cases import make_model

GAMMA = 0.9
HORIZON = 2
# Two episodes of the hand-made dataset: the first terminates after 3 steps, the second is truncated after 4.
EPISODE_LENGTHS = (3, 4)
# Observations encode (transition index, episode) as (i / INDEX_SCALE, episode / INDEX_SCALE), inside [-1, 1].
INDEX_SCALE = 10.0
TINY = {"net_arch": [16], "critic_net_arch": [16]}
N_CANDIDATES = 4


def hand_made_dataset() -> dict[str, np.ndarray]:
    episodes = np.repeat(np.arange(len(EPISODE_LENGTHS)), EPISODE_LENGTHS)
    n = len(episodes)
    index = np.arange(n, dtype=np.float32)
    last = np.cumsum(EPISODE_LENGTHS) - 1
    terminals, timeouts = np.zeros(n, bool), np.zeros(n, bool)
    terminals[last[0]], timeouts[last[1]] = True, True
    return {
        "observations": np.stack([index, episodes], axis=1).astype(np.float32) / INDEX_SCALE,
        "actions": np.stack([index, -index], axis=1).astype(np.float32) / INDEX_SCALE,
        "rewards": (index + 1) * np.where(episodes == 0, 1.0, 10.0).astype(np.float32),
        "next_observations": np.stack([index + 1, episodes], axis=1).astype(np.float32) / INDEX_SCALE,
        "terminals": terminals,
        "timeouts": timeouts,
    }


def navigation_dataset(n_episodes: int = 3, max_steps: int = 12, seed: int = 0) -> dict[str, np.ndarray]:
    """Short random-action episodes of the navigation task, cut by a time limit unless they hit something."""
    env, rng = gym.make(NAVIGATION_ENV_ID), np.random.default_rng(seed)
    keys = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
    rows: dict[str, list] = {key: [] for key in keys}
    for episode in range(n_episodes):
        observation, _ = env.reset(seed=episode)
        for step in range(max_steps):
            action = rng.uniform(-1, 1, 2).astype(np.float32)
            next_observation, reward, terminated, truncated, _ = env.step(action)
            truncated = (truncated or step == max_steps - 1) and not terminated
            values = (observation, action, reward, next_observation, terminated, truncated)
            for key, value in zip(keys, values, strict=True):
                rows[key].append(value)
            observation = next_observation
            if terminated or truncated:
                break
    return {key: np.array(values) for key, values in rows.items()}


def make_chunked(chunk_size: int, n_action_steps: int | None) -> CoQL:
    """A tiny CoQL that plans chunks of ``chunk_size`` actions on the navigation task."""
    return make_model(
        CoQL,
        NAVIGATION_ENV_ID,
        navigation_dataset(),
        chunk_size=chunk_size,
        n_action_steps=n_action_steps,
        n_action_samples=N_CANDIDATES,
        batch_size=16,
        policy_kwargs=TINY,
    )


def count_planned_chunks(model) -> list[int]:
    """Observations the policy plans a chunk for, one entry per sample_actions call."""
    planned: list[int] = []
    sample_actions = model.policy.sample_actions
    n_candidates = model.policy.n_action_samples if model.policy.use_critic else 1

    def counting(features, generator=None):
        planned.append(features.shape[0] // n_candidates)
        return sample_actions(features, generator)

    model.policy.sample_actions = counting
    return planned


def test_windows_stay_inside_episodes():
    data = hand_made_dataset()
    buffer = OfflineReplayBuffer(load_offline_data(data), gym.spaces.Box(-1, 1, (2,), np.float32))
    # Episode 0 holds transitions 0-2, episode 1 holds 3-6: H = 2 windows start anywhere but an episode's last step.
    assert buffer.window_starts(HORIZON).tolist() == [0, 1, 3, 4, 5]
    windows = buffer.sample_windows(256, HORIZON, th.Generator().manual_seed(0))
    starts = th.round(windows.observations[:, 0] * INDEX_SCALE).long()
    assert set(starts.tolist()) == {0, 1, 3, 4, 5}
    steps = starts.unsqueeze(1) + th.arange(HORIZON)
    th.testing.assert_close(windows.actions, th.as_tensor(data["actions"])[steps])
    th.testing.assert_close(windows.next_observations, th.as_tensor(data["next_observations"])[steps[:, -1]])
    th.testing.assert_close(windows.dones.squeeze(1), th.as_tensor(data["terminals"], dtype=th.float32)[steps[:, -1]])


def test_h_step_return_and_bootstrap_discount_are_exact():
    data = hand_made_dataset()
    model = make_model(
        CoQL, NAVIGATION_ENV_ID, data, chunk_size=HORIZON, gamma=GAMMA, normalize_observations=False, policy_kwargs=TINY
    )
    batch = model._sample_training_batch(256)
    starts = th.round(batch.features[:, 0] * INDEX_SCALE).long()
    rewards, terminals = th.as_tensor(data["rewards"]), th.as_tensor(data["terminals"], dtype=th.float32)
    # Eq. 12 with H = 2: r_i + gamma r_{i+1}, and gamma^2 (1 - done_{i+1}).
    discounts = batch.bootstrap_discounts
    th.testing.assert_close(batch.returns.squeeze(1), rewards[starts] + GAMMA * rewards[starts + 1])
    th.testing.assert_close(discounts.squeeze(1), GAMMA**HORIZON * (1 - terminals[starts + 1]))
    th.testing.assert_close(batch.next_features, th.as_tensor(data["next_observations"])[starts + 1])
    assert batch.actions.shape == (256, HORIZON * 2)
    # The window ending on the termination (start 1) drops the bootstrap; the one ending on the truncation
    # (start 5) keeps it.
    assert discounts[starts == 1].eq(0).all() and discounts[starts == 5].eq(GAMMA**HORIZON).all()


def test_predict_replans_every_n_action_steps_and_at_episode_start():
    model = make_chunked(chunk_size=4, n_action_steps=2)
    assert model.policy.action_dim == 4 * 2 and model.actor.action_dim == 4 * 2
    planned = count_planned_chunks(model)
    observation = np.array([-0.7, 0.0], np.float32)
    state = None
    for _ in range(6):
        n_planned = len(planned)
        action, next_state = model.predict(observation, state=state)
        if len(planned) == n_planned:  # no replan: the action is the head of the queue the state carried
            np.testing.assert_allclose(action, model.policy.unscale_action(state[0][0, 0]), rtol=1e-6)
        state = next_state
    assert planned == [1, 1, 1]  # calls 1, 3 and 5
    model.predict(observation, state=state, episode_start=np.array([True]))
    assert planned == [1, 1, 1, 1], "a new episode must not finish the previous episode's chunk"


def test_batched_predict_replans_each_env_on_its_own():
    model = make_chunked(chunk_size=3, n_action_steps=3)
    planned = count_planned_chunks(model)
    observations = np.tile(np.array([-0.7, 0.0], np.float32), (3, 1))
    actions, state = model.predict(observations)
    assert actions.shape == (3, 2) and np.all(np.abs(actions) <= 1) and planned == [3]
    actions, state = model.predict(observations, state=state, episode_start=np.array([False, True, False]))
    assert planned == [3, 1] and state[1].tolist() == [1, 2, 1]


def test_evaluate_policy_runs_a_chunked_model():
    model = make_chunked(chunk_size=4, n_action_steps=None)
    assert model.n_action_steps == 4
    env = Monitor(gym.make(NAVIGATION_ENV_ID))
    rewards, lengths = evaluate_policy(model, env, n_eval_episodes=2, return_episode_rewards=True)
    assert len(rewards) == len(lengths) == 2


def test_most_coherent_candidates_keep_the_chunks_that_continue_the_previous_one():
    from sb3_coql.common.chunking import most_coherent_candidates

    # Two observations, five candidate chunks of H = 3 two-d actions; the previous chunk left 2 actions unexecuted.
    generator = th.Generator().manual_seed(0)
    candidates = th.rand((2, 5, 6), generator=generator) * 2 - 1
    tails = candidates[[0, 1], [3, 1], :4].reshape(2, 2, 2) + 0.01  # obs 0 continues candidate 3, obs 1 candidate 1
    kept = most_coherent_candidates(candidates, tails, n_keep=2)
    assert kept.shape == (2, 2, 6)
    th.testing.assert_close(kept[0, 0], candidates[0, 3])
    th.testing.assert_close(kept[1, 0], candidates[1, 1])
    # Only the overlapping H - k actions count: the last action of a chunk never changes the choice.
    changed = candidates.clone()
    changed[..., 4:] = 5.0
    th.testing.assert_close(most_coherent_candidates(changed, tails, 2)[..., :4], kept[..., :4])
    # Keeping all N returns every candidate, closest first.
    everything = most_coherent_candidates(candidates, tails, n_keep=5)
    assert sorted(map(tuple, everything[0].tolist())) == sorted(map(tuple, candidates[0].tolist()))


def two_mode_candidates(model, up_first: bool = True):
    """Candidates of two modes, all-up and all-down chunks, with the critic preferring the mode not yet chosen."""
    calls = []

    def sample_candidates(features, generator):
        up = th.zeros(model.policy.chunk_size, 2)
        up[:, 1] = 0.5 + 0.01 * th.arange(model.policy.chunk_size)
        chunks = th.stack([up.flatten(), -up.flatten()] * (N_CANDIDATES // 2))
        return chunks.unsqueeze(0).expand(features.shape[0], -1, -1).clone()

    def candidate_scores(features, candidates):
        # The first plan prefers up (or down); every later one prefers the other mode than the last chosen.
        prefer_up = up_first if not calls else calls[-1] < 0
        calls.append(1 if prefer_up else -1)
        sign = 1.0 if prefer_up else -1.0
        return sign * candidates[..., 1]

    model.policy.sample_candidates = sample_candidates
    model.policy.candidate_scores = candidate_scores
    return calls


def executed_modes(model, n_steps: int, deterministic: bool = True) -> list[int]:
    obs = np.array([-0.7, 0.0], np.float32)
    state, start, modes = None, np.ones(1, bool), []
    for _ in range(n_steps):
        action, state = model.predict(obs, state=state, episode_start=start, deterministic=deterministic)
        start = np.zeros(1, bool)
        modes.append(int(np.sign(action[1])))
    return modes


def test_coherent_selection_keeps_the_executed_mode_where_the_arg_max_switches():
    model = make_chunked(chunk_size=4, n_action_steps=2)
    two_mode_candidates(model)
    # Plain arg-max follows a critic that prefers the other mode at every replan: up, down, up, ...
    assert executed_modes(model, 6) == [1, 1, -1, -1, 1, 1]
    # Keeping the half of the candidates closest to the unexecuted tail keeps going up.
    model.policy.coherence_keep_fraction = 0.5
    two_mode_candidates(model)
    assert executed_modes(model, 6) == [1] * 6
    # A new episode has no tail: the first plan is the critic's choice again.
    two_mode_candidates(model, up_first=False)
    assert executed_modes(model, 2) == [-1, -1]


def test_coherent_bc_keeps_the_executed_mode_where_sampling_switches():
    model = make_model(
        DiffusionBC, NAVIGATION_ENV_ID, navigation_dataset(), chunk_size=4, n_action_steps=2, batch_size=16,
        policy_kwargs={"net_arch": [16], "n_action_samples": N_CANDIDATES},
    )
    up = th.zeros(4, 2)
    up[:, 1] = 0.5
    modes = th.stack([up.flatten(), -up.flatten()])

    def sample_actions(features, generator=None):
        # One sample: the up or the down chunk, at random, as from a two-mode dataset; N candidates: half of each.
        if features.shape[0] == 1:
            return modes[th.randint(0, 2, (1,), generator=generator)]
        return modes[th.arange(features.shape[0]) % 2]

    model.policy.sample_actions = sample_actions
    model.policy.seed_sampling(0)
    # One sample per replan, no critic: the mode is drawn anew at every replan.
    assert len(set(executed_modes(model, 20, deterministic=False))) == 2
    # Among the half of the candidates closest to the unexecuted tail: the first plan's mode throughout.
    model.policy.coherence_keep_fraction = 0.5
    for _ in range(3):
        assert len(set(executed_modes(model, 20, deterministic=False))) == 1


def test_coherence_keep_fraction_is_saved_and_checked(tmp_path):
    model = make_model(
        CoQL, NAVIGATION_ENV_ID, navigation_dataset(), chunk_size=4, n_action_steps=2,
        policy_kwargs={"coherence_keep_fraction": 0.25},
    )
    model.save(tmp_path / "coherent")
    assert CoQL.load(tmp_path / "coherent").policy.coherence_keep_fraction == 0.25
    with pytest.raises(ValueError, match="coherence_keep_fraction must lie in"):
        make_model(
            CoQL, NAVIGATION_ENV_ID, navigation_dataset(), chunk_size=4, policy_kwargs={"coherence_keep_fraction": 0.0}
        )
