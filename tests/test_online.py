"""
Offline-to-online fine-tuning (``learn(online=True)``): SB3's own rollout loop and replay buffer, batches that mix
offline and online data in the documented ratio (fixed, appended or following the buffer's growth), the warm-up the
offline policy collects, exact resume, VecEnvs, and the offline dataset left untouched.
"""

import hashlib

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import LinearSchedule

from sb3_coql import IQL, CoQL, DiffusionBC
from tests.algorithm_cases import ALGORITHM_CASES, AlgorithmCase, cases
from tests.good_bad import SMALL_NETWORKS

HORIZON = 5
OFFLINE_REWARD = 10.0  # no online transition can earn it: every online reward lies in [-2, 0]
# Few candidates: the online loop predicts every env step, and these tests check mechanics, not returns.
FEW_CANDIDATES = {"n_action_samples": 4}


def online_cases() -> list:
    """Every unchunked case of the shared table whose algorithm can be fine-tuned online (all but DiffusionBC)."""
    return [param for param in cases(chunked=False) if param.values[0].algo_class.supports_online_finetuning]


class ReachEnv(gym.Env):
    """x starts at -0.5 (always: reset is deterministic, so a resumed run can repeat an uninterrupted one) and moves
    by the action; reward -|x - 0.5|; every episode lasts HORIZON steps and is truncated, never terminated."""

    def __init__(self):
        self.observation_space = spaces.Box(-2.0, 2.0, (1,), np.float32)
        self.action_space = spaces.Box(-0.5, 0.5, (1,), np.float32)
        self._x, self._t = -0.5, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._x, self._t = -0.5, 0
        return np.array([self._x], np.float32), {}

    def step(self, action):
        self._x = float(np.clip(self._x + float(action[0]), -2.0, 2.0))
        self._t += 1
        reward = -abs(self._x - 0.5)
        return np.array([self._x], np.float32), reward, False, self._t >= HORIZON, {"is_success": reward > -0.1}


def offline_dataset(n_episodes: int = 40, seed: int = 0) -> dict[str, np.ndarray]:
    """Random-action episodes of ReachEnv, every reward replaced by OFFLINE_REWARD so its rows can be told apart."""
    rng = np.random.default_rng(seed)
    observations, actions, next_observations = [], [], []
    for _ in range(n_episodes):
        x = -0.5
        for _ in range(HORIZON):
            action = rng.uniform(-0.5, 0.5)
            observations.append([x])
            x = float(np.clip(x + action, -2.0, 2.0))
            actions.append([action])
            next_observations.append([x])
    n = n_episodes * HORIZON
    return {
        "observations": np.array(observations, np.float32),
        "actions": np.array(actions, np.float32),
        "rewards": np.full(n, OFFLINE_REWARD, np.float32),
        "next_observations": np.array(next_observations, np.float32),
        "terminals": np.zeros(n, bool),
        "timeouts": np.arange(n) % HORIZON == HORIZON - 1,
    }


def make(case: AlgorithmCase, env, dataset, **settings):
    """The case's model with small batches and, for the diffusion policies, few candidates at predict."""
    settings = {"batch_size": 32, **(FEW_CANDIDATES if case.is_diffusion else {}), **settings}
    return case.make(env, dataset, **settings)


IQL_CASE = next(case for case in ALGORITHM_CASES if case.id == "iql")
COQL_CASE = next(case for case in ALGORITHM_CASES if case.id == "coql")


def offline_rows(model, batch_size: int) -> int:
    """How many rows of a fresh training batch come from the offline data (their reward is OFFLINE_REWARD)."""
    batch = model._sample_training_batch(batch_size)
    return int(th.isclose(batch.returns, th.tensor(OFFLINE_REWARD)).sum())


@pytest.mark.parametrize("ratio", [0.25, 0.5, 1.0])
def test_batches_mix_offline_and_online_data_in_the_given_ratio(ratio):
    model = make(IQL_CASE, ReachEnv(), offline_dataset(), offline_data_ratio=ratio)
    assert offline_rows(model, 64) == 64, "before any online data every row is offline"
    model.learn(3 * HORIZON, online=True)
    assert model.replay_buffer.pos == 3 * HORIZON
    assert offline_rows(model, 64) == round(ratio * 64)


def test_without_a_ratio_online_transitions_are_appended_to_the_offline_data():
    """IQL's fine-tuning: uniform over the union, so the offline share is N_offline / (N_offline + N_online)."""
    data = offline_dataset(n_episodes=8)  # 40 offline transitions
    model = make(IQL_CASE, ReachEnv(), data, offline_data_ratio=None, learning_starts=60)
    model.learn(40, online=True)  # 40 online transitions, no gradient step yet
    share = np.mean([offline_rows(model, 256) for _ in range(20)]) / 256
    assert share == pytest.approx(0.5, abs=0.03)


def test_a_ratio_schedule_follows_the_online_buffers_growth():
    """
    A schedule of the offline share is called with the buffer's free capacity 1 - n_online / buffer_size:
    LinearSchedule(1.0, 0.5, 0.5) falls from all offline to 50/50 while the buffer fills its first half, then stays.
    """
    schedule = LinearSchedule(1.0, 0.5, 0.5)
    capacity = 8 * HORIZON
    model = make(IQL_CASE, ReachEnv(), offline_dataset(), offline_data_ratio=schedule, buffer_size=capacity)
    model.learn(2 * HORIZON, online=True)  # a quarter of the buffer: offline share 1 - 0.5 * 0.25 / 0.5 = 0.75
    assert offline_rows(model, 64) == round(schedule(1 - 2 * HORIZON / capacity) * 64) == 48
    model.learn(4 * HORIZON, online=True, reset_num_timesteps=False)  # three quarters: past the ramp
    assert model.replay_buffer.pos == 6 * HORIZON
    assert offline_rows(model, 64) == round(schedule(1 - 6 * HORIZON / capacity) * 64) == 32


def test_the_ratio_must_be_a_share():
    with pytest.raises(ValueError, match=r"offline_data_ratio must lie in \[0, 1\]"):
        make(IQL_CASE, ReachEnv(), offline_dataset(), offline_data_ratio=1.5)
    with pytest.raises(ValueError, match=r"offline_data_ratio must lie in \[0, 1\]"):
        make(IQL_CASE, ReachEnv(), offline_dataset(), offline_data_ratio="proportional")
    model = make(IQL_CASE, ReachEnv(), offline_dataset(), offline_data_ratio=lambda free_capacity: 2.0)
    with pytest.raises(ValueError, match=r"returned 2.0 .* must return the offline share of the batch, in \[0, 1\]"):
        model.learn(2, online=True)


@pytest.mark.parametrize("algorithm", online_cases())
def test_every_algorithm_fine_tunes_through_sb3s_loop_and_leaves_the_dataset_unchanged(algorithm, tmp_path):
    data = offline_dataset()
    digest = {key: hashlib.sha256(value.tobytes()).hexdigest() for key, value in data.items()}
    model = make(algorithm, ReachEnv(), data)
    model.learn(20)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    offline_updates = model._n_updates
    model.learn(4 * HORIZON, online=True, log_interval=1)
    assert model.num_timesteps == 4 * HORIZON, "online, total_timesteps counts env steps"
    assert model._n_updates == offline_updates + 4 * HORIZON, "train_freq=1, gradient_steps=1: one update per step"
    assert model.replay_buffer.pos == 4 * HORIZON
    assert {key: hashlib.sha256(value.tobytes()).hexdigest() for key, value in data.items()} == digest
    logged = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert {"rollout/ep_rew_mean", "rollout/success_rate", "train/critic_loss"} <= set(logged)


def test_online_data_enters_training_with_the_dataset_reward_transform():
    model = make(IQL_CASE, ReachEnv(), offline_dataset(), reward_scale=2.0, reward_bias=-1.0, offline_data_ratio=0.0)
    model.learn(HORIZON, online=True)
    batch = model._sample_training_batch(64)
    stored = model.replay_buffer.rewards[:HORIZON, 0]
    assert set(np.round(batch.returns.squeeze(1).numpy(), 5)) <= set(np.round(2.0 * stored - 1.0, 5))
    assert th.all(batch.bootstrap_discounts == model.gamma), "truncations (time limits) still bootstrap"


def test_vec_env_fine_tuning_fills_one_buffer_column_per_env(tmp_path):
    env = make_vec_env(ReachEnv, n_envs=3, seed=0)
    model = make(COQL_CASE, env, offline_dataset())
    model.learn(10)
    model.learn(6 * HORIZON, online=True)
    assert model.num_timesteps == 6 * HORIZON
    assert model.replay_buffer.pos == 2 * HORIZON  # 3 envs step together
    assert model.replay_buffer.observations.shape[1] == 3
    assert len(model.ep_info_buffer) == 6, "Monitor's episodes are counted as SB3 counts them"


def stored_actions(model, n: int) -> np.ndarray:
    """The first ``n`` actions of the (single-env) replay buffer, in the env's action space."""
    return model.policy.unscale_action(model.replay_buffer.actions[:n, 0])


def uniform_actions(seed: int, n: int) -> np.ndarray:
    """What SB3's warm-up takes: ``action_space.sample()``, the space seeded with the model's seed."""
    space = ReachEnv().action_space
    space.seed(seed)
    return np.array([space.sample() for _ in range(n)])


def predicted_actions(model, n: int) -> np.ndarray:
    """``predict(obs, deterministic=False)`` along ReachEnv's episodes (deterministic resets), as SB3 calls it."""
    env, actions = ReachEnv(), []
    obs, _ = env.reset()
    for _ in range(n):
        action, _ = model.predict(obs[None], deterministic=False)
        actions.append(action[0])
        obs, _, terminated, truncated, _ = env.step(action[0])
        if terminated or truncated:
            obs, _ = env.reset()
    return np.array(actions)


@pytest.mark.parametrize("algorithm", online_cases())
def test_the_offline_policy_collects_the_warm_up_without_updating(algorithm):
    """warmup_actions="policy" (the default): during learning_starts the policy acts as predict(deterministic=False)."""
    data = offline_dataset()
    digest = {key: hashlib.sha256(value.tobytes()).hexdigest() for key, value in data.items()}
    model, twin = (make(algorithm, ReachEnv(), data, learning_starts=3 * HORIZON) for _ in range(2))
    for offline in (model, twin):
        offline.learn(10)
    offline_policy = {name: value.clone() for name, value in model.policy.state_dict().items()}
    assert model.warmup_actions == "policy"
    model.learn(3 * HORIZON, online=True)
    assert model._n_updates == 10, "learning_starts keeps SB3's meaning: no gradient step during the warm-up"
    for name, value in model.policy.state_dict().items():
        th.testing.assert_close(value, offline_policy[name], rtol=0, atol=0, msg=name)
    actions = stored_actions(model, 3 * HORIZON)
    np.testing.assert_allclose(actions, predicted_actions(twin, 3 * HORIZON), rtol=0, atol=1e-6)
    assert not np.allclose(actions, uniform_actions(0, 3 * HORIZON), atol=1e-3), "not SB3's uniform warm-up"
    assert {key: hashlib.sha256(value.tobytes()).hexdigest() for key, value in data.items()} == digest


def test_a_random_warm_up_takes_sb3s_uniform_actions():
    model = make(IQL_CASE, ReachEnv(), offline_dataset(), learning_starts=3 * HORIZON, warmup_actions="random")
    model.learn(10)
    model.learn(4 * HORIZON, online=True)
    warm_up = stored_actions(model, 3 * HORIZON)
    np.testing.assert_allclose(warm_up, uniform_actions(0, 3 * HORIZON), rtol=0, atol=1e-6)
    assert model._n_updates == 10 + HORIZON, "updates start after learning_starts, as in SAC"


def test_an_unknown_warm_up_is_refused_with_the_choices():
    refused = r"warmup_actions must be one of \('policy', 'random'\), got 'expert'"
    with pytest.raises(ValueError, match=refused):
        make(IQL_CASE, ReachEnv(), offline_dataset(), warmup_actions="expert")
    model = make(IQL_CASE, ReachEnv(), offline_dataset())
    model.warmup_actions = "expert"  # an attribute, read again when learn(online=True) starts
    with pytest.raises(ValueError, match=refused):
        model.learn(5, online=True)
    assert model.replay_buffer is None


def test_the_warm_up_setting_is_saved_and_loaded_without_unpickling(tmp_path):
    model = make(COQL_CASE, ReachEnv(), offline_dataset(), learning_starts=3 * HORIZON, warmup_actions="random")
    model.save(tmp_path / "model")
    loaded = CoQL.load(tmp_path / "model", env=ReachEnv())  # the default load reads only safe_data.json
    assert loaded.warmup_actions == "random"
    assert loaded.learning_starts == 3 * HORIZON


@pytest.mark.parametrize("algorithm", online_cases())
def test_a_frozen_actor_keeps_its_offline_weights_while_the_critics_fine_tune(algorithm):
    """online_actor_learning_rate=0.0: the actor's weights stay as offline training left them, the critics learn."""
    model = make(algorithm, ReachEnv(), offline_dataset(), online_actor_learning_rate=0.0)
    model.learn(10)
    actor = {name: value.clone() for name, value in model.actor.state_dict().items()}
    critic = {name: value.clone() for name, value in model.critic.state_dict().items()}
    model.learn(3 * HORIZON, online=True)
    assert model._n_updates == 10 + 3 * HORIZON
    assert model.actor.optimizer.param_groups[0]["lr"] == 0.0
    for name, value in model.actor.state_dict().items():
        th.testing.assert_close(value, actor[name], rtol=0, atol=0, msg=name)
    assert any(not th.equal(value, critic[name]) for name, value in model.critic.state_dict().items())


def test_the_online_actor_rate_applies_online_only_and_is_saved(tmp_path):
    model = make(COQL_CASE, ReachEnv(), offline_dataset(), learning_rate=1e-3, online_actor_learning_rate=1e-5)
    model.learn(5)
    assert model.actor.optimizer.param_groups[0]["lr"] == 1e-3, "offline training keeps the actor's schedule"
    model.learn(HORIZON, online=True)
    assert model.actor.optimizer.param_groups[0]["lr"] == 1e-5
    assert model.critic.optimizer.param_groups[0]["lr"] == 1e-3, "only the actor's rate changes"
    model.save(tmp_path / "model")
    assert CoQL.load(tmp_path / "model", env=ReachEnv()).online_actor_learning_rate == 1e-5


def test_a_bad_online_actor_rate_is_refused_with_the_fix():
    refused = r"online_actor_learning_rate must be None or a finite number >= 0, got -0.1.*0.0 freezes the actor"
    with pytest.raises(ValueError, match=refused):
        make(IQL_CASE, ReachEnv(), offline_dataset(), online_actor_learning_rate=-0.1)
    model = make(IQL_CASE, ReachEnv(), offline_dataset())
    model.online_actor_learning_rate = float("nan")  # an attribute, read again when learn(online=True) starts
    with pytest.raises(ValueError, match="online_actor_learning_rate must be None or a finite number"):
        model.learn(5, online=True)


RESUMED_SETTINGS = {
    "defaults": {},
    # The save falls inside the warm-up, and the ratio still ramps: both must continue where they stopped.
    "policy-warm-up-and-schedule": {
        "learning_starts": 3 * HORIZON,
        "warmup_actions": "policy",
        "offline_data_ratio": LinearSchedule(1.0, 0.5, 1.0),
        "buffer_size": 50,
    },
    "random-warm-up": {"learning_starts": 3 * HORIZON, "warmup_actions": "random"},
    "online-actor-rate": {"online_actor_learning_rate": 1e-4},
}


@pytest.mark.parametrize("settings", RESUMED_SETTINGS.values(), ids=RESUMED_SETTINGS)
def test_a_resumed_fine_tuning_run_equals_an_uninterrupted_one(settings, tmp_path):
    """save + save_replay_buffer + load + load_replay_buffer in the middle repeats the uninterrupted run exactly."""
    data = offline_dataset()
    uninterrupted = make(COQL_CASE, ReachEnv(), data, **settings)
    uninterrupted.learn(10)
    uninterrupted.learn(4 * HORIZON, online=True)

    first_half = make(COQL_CASE, ReachEnv(), data, **settings)
    first_half.learn(10)
    first_half.learn(2 * HORIZON, online=True)  # stops at an episode boundary: the env's state is its reset state
    first_half.save(tmp_path / "model")
    first_half.save_replay_buffer(tmp_path / "buffer")
    resumed = CoQL.load(tmp_path / "model", env=ReachEnv(), dataset=data)
    resumed.load_replay_buffer(tmp_path / "buffer")
    assert resumed.warmup_actions == first_half.warmup_actions
    assert repr(resumed.offline_data_ratio) == repr(first_half.offline_data_ratio)
    resumed.learn(2 * HORIZON, online=True, reset_num_timesteps=False)

    assert resumed.num_timesteps == uninterrupted.num_timesteps
    assert resumed._n_updates == uninterrupted._n_updates
    np.testing.assert_array_equal(resumed.replay_buffer.actions, uninterrupted.replay_buffer.actions)
    for name, expected in uninterrupted.policy.state_dict().items():
        th.testing.assert_close(resumed.policy.state_dict()[name], expected, rtol=0, atol=0, msg=name)


def test_fine_tuning_improves_on_a_bad_offline_policy():
    """The offline data only ever moves away from the goal; online experience shows where the reward is."""
    data = offline_dataset()
    data["actions"] = -np.abs(data["actions"])  # always left, away from x = 0.5
    x = data["observations"][:, 0]
    data["next_observations"] = np.clip(x + data["actions"][:, 0], -2, 2)[:, None]
    data["rewards"] = -np.abs(data["next_observations"][:, 0] - 0.5)
    model = IQL("MlpPolicy", ReachEnv(), dataset=data, seed=0, batch_size=64, learning_starts=200, temperature=10.0)
    model.learn(500)

    def mean_return(model) -> float:
        env, total = ReachEnv(), 0.0
        obs, _ = env.reset()
        for _ in range(HORIZON):
            obs, reward, *_ = env.step(model.predict(obs, deterministic=True)[0])
            total += reward
        return total

    offline_return = mean_return(model)
    model.learn(1500, online=True)
    assert mean_return(model) > offline_return + 1.0


@pytest.mark.parametrize("warmup_actions", ["policy", "random"])
def test_diffusion_bc_and_chunked_models_are_refused_with_the_reason(warmup_actions):
    with pytest.raises(ValueError, match="reads no rewards"):
        behaviour_cloning = DiffusionBC("MlpPolicy", ReachEnv(), offline_dataset(), policy_kwargs=SMALL_NETWORKS)
        behaviour_cloning.learn(5, online=True)
    # learning_starts: a warm-up would not act before the refusal either.
    chunked = CoQL(
        "MlpPolicy",
        ReachEnv(),
        dataset=offline_dataset(),
        policy_kwargs=SMALL_NETWORKS,
        chunk_size=2,
        learning_starts=10,
        warmup_actions=warmup_actions,
    )
    with pytest.raises(ValueError, match="chunk_size=2 cannot be fine-tuned online"):
        chunked.learn(5, online=True)
    assert chunked.replay_buffer is None
