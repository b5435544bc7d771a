"""Tests of the navigation environment (both versions), its scripted demonstrator and the navigation Minari datasets."""

import gymnasium as gym
import numpy as np
import pytest

import sb3_coql.envs  # noqa: F401  (registers the environment)
from sb3_coql.datasets import DatasetError, load_offline_data
from sb3_coql.datasets.navigation import (
    DEFAULT_N_EPISODES,
    NAVIGATION_DATASET_IDS,
    NAVIGATION_NOISY,
    NAVIGATION_OPT,
    NAVIGATION_SLOW,
    NAVIGATION_V2_DATASET_IDS,
    SLOW_SPEEDS,
    build_navigation_dataset,
    navigation_env_id,
    summarize_navigation_dataset,
)
from sb3_coql.datasets.registry import get_dataset_builder
from sb3_coql.envs import NAVIGATION_ENV_ID, NAVIGATION_V1_ENV_ID
from sb3_coql.envs.navigation import (
    COLLISION_REWARD,
    GOAL_POSITION,
    GOAL_RADIUS,
    GOAL_SLACK_STEPS,
    MAX_EPISODE_STEPS,
    MAX_SPEED,
    SLIT_CENTERS_Y,
    SLIT_WIDTH,
    START_POSITION,
    STEP_REWARD,
    WALL_HALF_THICKNESS,
    NavigationDemonstrator,
    NavigationEnv,
    first_contact,
    goal_slack_steps,
    minimum_steps_to_goal,
    optimal_return,
)

N_SMALL_EPISODES = 20
RIGHT = np.array([1.0, 0.0], dtype=np.float32)
LEFT = -RIGHT
INFO_KEYS = {"is_success", "collision"}


@pytest.fixture
def minari_dir(tmp_path, monkeypatch):
    # Minari reads MINARI_DATASETS_PATH at every call, so setting it here keeps the tests off ~/.minari.
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    return tmp_path


def _env_at(position: tuple[float, float]) -> NavigationEnv:
    env = NavigationEnv()
    env.reset(options={"position": position})
    return env


def test_registered_env_has_spaces_and_time_limit():
    env = gym.make(NAVIGATION_ENV_ID)
    assert env.spec.max_episode_steps == MAX_EPISODE_STEPS
    assert env.observation_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    _, info = env.reset(seed=0)
    assert set(info) == INFO_KEYS and not info["is_success"]
    # Standing still never terminates: the episode is cut by the time limit with -1 per step.
    rewards = []
    for _ in range(MAX_EPISODE_STEPS):
        _, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        rewards.append(reward)
        assert set(info) == INFO_KEYS
        assert not terminated
    assert truncated
    assert rewards == [STEP_REWARD] * MAX_EPISODE_STEPS


def test_wall_outside_slit_collides():
    env = _env_at((-WALL_HALF_THICKNESS - 0.5 * MAX_SPEED, 0.0))
    obs, reward, terminated, truncated, info = env.step(RIGHT)
    assert reward == COLLISION_REWARD
    assert terminated and not truncated
    assert info == {"is_success": False, "collision": True}
    # The agent stops on the wall face instead of entering it.
    np.testing.assert_allclose(obs, [-WALL_HALF_THICKNESS, 0.0], atol=1e-6)


def test_passing_through_slit_is_free():
    env = _env_at((-WALL_HALF_THICKNESS - 0.5 * MAX_SPEED, SLIT_CENTERS_Y[0]))
    for _ in range(3):
        obs, reward, terminated, _, info = env.step(RIGHT)
        assert reward == STEP_REWARD and not terminated and not info["collision"]
    assert obs[0] > WALL_HALF_THICKNESS


def test_segment_check_prevents_tunnelling():
    # Both end points are free, but the segment crosses solid wall between the slits.
    start, end = np.array([-0.2, 0.0]), np.array([0.2, 0.0])
    assert first_contact(start, end) == pytest.approx((0.2 - WALL_HALF_THICKNESS) / 0.4)
    # Entering through a slit but leaving its y-range while still inside the wall band also collides.
    slit_top = SLIT_CENTERS_Y[0] + SLIT_WIDTH / 2
    assert first_contact(np.array([0.0, SLIT_CENTERS_Y[0]]), np.array([0.0, slit_top + 0.05])) == pytest.approx(
        (slit_top - SLIT_CENTERS_Y[0]) / (slit_top + 0.05 - SLIT_CENTERS_Y[0])
    )
    assert first_contact(np.array([-0.2, SLIT_CENTERS_Y[1]]), np.array([0.2, SLIT_CENTERS_Y[1]])) is None


def test_arena_boundary_collides_and_observation_stays_in_box():
    env = _env_at((-1.0 + 0.5 * MAX_SPEED, 0.3))
    obs, reward, terminated, _, info = env.step(LEFT)
    assert reward == COLLISION_REWARD and terminated and info["collision"]
    assert env.observation_space.contains(obs)
    np.testing.assert_allclose(obs, [-1.0, 0.3], atol=1e-6)


def test_reaching_goal_terminates_with_success():
    # Two steps short of the goal edge (minus a margin), so the first step is outside and the second inside.
    start_x = GOAL_POSITION[0] - GOAL_RADIUS - 1.5 * MAX_SPEED
    env = _env_at((start_x, GOAL_POSITION[1]))
    _, reward, terminated, _, info = env.step(RIGHT)
    assert reward == STEP_REWARD and not terminated and not info["is_success"]
    _, reward, terminated, _, info = env.step(RIGHT)
    assert reward == 0.0 and terminated
    assert info == {"is_success": True, "collision": False}


def test_actions_are_clipped():
    env = _env_at((-0.5, 0.0))
    obs, *_ = env.step(np.array([10.0, -10.0], dtype=np.float32))
    np.testing.assert_allclose(obs, [-0.5 + MAX_SPEED, -MAX_SPEED], atol=1e-6)


def test_render_draws_goal_and_agent():
    env = NavigationEnv(render_mode="rgb_array")
    env.reset()
    image = env.render()
    assert image.shape[2] == 3 and image.dtype == np.uint8
    size = image.shape[0]
    goal_pixel = image[size // 2, int((GOAL_POSITION[0] + 1.0) / 2.0 * size)]
    assert goal_pixel[1] > goal_pixel[0] and goal_pixel[1] > goal_pixel[2]  # green
    assert NavigationEnv().render() is None


@pytest.mark.parametrize("seed", range(4))
def test_demonstrator_reaches_goal_through_either_slit(seed):
    env = gym.make(NAVIGATION_ENV_ID)
    demonstrator = NavigationDemonstrator(seed=seed)
    slits_used = set()
    for episode in range(6):
        obs, _ = env.reset(seed=seed * 100 + episode)
        slit = demonstrator.reset()
        slits_used.add(slit)
        max_abs_y_at_wall = 0.0
        while True:
            action = demonstrator(obs)
            assert env.action_space.contains(action)
            obs, _, terminated, truncated, info = env.step(action)
            if abs(obs[0]) <= WALL_HALF_THICKNESS:
                max_abs_y_at_wall = max(max_abs_y_at_wall, abs(obs[1] - SLIT_CENTERS_Y[slit]))
            if terminated or truncated:
                break
        assert info["is_success"] and not info["collision"]
        # It crosses on the centre line of the slit it chose, reached long before the wall.
        assert max_abs_y_at_wall < SLIT_WIDTH / 4
    assert slits_used == {0, 1}


def test_dataset_is_reproducible_and_recovers_env(minari_dir):
    first = build_navigation_dataset(NAVIGATION_NOISY, n_episodes=N_SMALL_EPISODES, seed=3)
    first_episodes = list(first.iterate_episodes())
    # Building again replaces the stored dataset instead of failing on the existing id.
    second = build_navigation_dataset(NAVIGATION_NOISY, n_episodes=N_SMALL_EPISODES, seed=3)
    assert second.total_episodes == N_SMALL_EPISODES
    assert (minari_dir / NAVIGATION_NOISY / "data").is_dir()
    for a, b in zip(first_episodes, second.iterate_episodes(), strict=True):
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        np.testing.assert_array_equal(a.terminations, b.terminations)
        np.testing.assert_array_equal(a.infos["is_success"], b.infos["is_success"])

    other = build_navigation_dataset(NAVIGATION_NOISY, n_episodes=N_SMALL_EPISODES, seed=4)
    assert not np.array_equal(next(other.iterate_episodes()).actions, first_episodes[0].actions)

    env = second.recover_environment()
    assert env.spec.id == NAVIGATION_ENV_ID
    assert env.observation_space == second.observation_space
    assert second.recover_environment(eval_env=True).spec.id == NAVIGATION_ENV_ID


def test_infos_record_success_and_noisy_is_worse_than_opt(minari_dir):
    opt = build_navigation_dataset(NAVIGATION_OPT, n_episodes=N_SMALL_EPISODES, seed=0)
    noisy = build_navigation_dataset(NAVIGATION_NOISY, n_episodes=N_SMALL_EPISODES, seed=0)
    for episode in opt.iterate_episodes():
        # One info per observation: the reset's and one per step.
        assert episode.infos["is_success"].shape == (len(episode) + 1,)
        assert episode.infos["is_success"][-1] and not episode.infos["is_success"][:-1].any()
        assert episode.terminations[-1] and episode.rewards[-1] == 0.0
    for episode in noisy.iterate_episodes():
        # Failures are collisions: -100 and terminated, never a success.
        if episode.infos["collision"][-1]:
            assert episode.rewards[-1] == COLLISION_REWARD and not episode.infos["is_success"][-1]
    opt_summary, noisy_summary = summarize_navigation_dataset(opt), summarize_navigation_dataset(noisy)
    assert opt_summary["success_rate"] == 1.0
    assert 0.0 < noisy_summary["success_rate"] < opt_summary["success_rate"]
    assert noisy_summary["mean_return"] < opt_summary["mean_return"]
    assert opt.storage.metadata["ref_max_score"] == pytest.approx(opt_summary["mean_return"])


def test_slow_dataset_scales_each_episode_by_one_speed(minari_dir):
    dataset = build_navigation_dataset(NAVIGATION_SLOW, n_episodes=N_SMALL_EPISODES, seed=0)
    speeds = set()
    for episode in dataset.iterate_episodes():
        # The noiseless demonstrator moves in x at the box's limit, +1, on every step: x is the episode's speed.
        np.testing.assert_allclose(episode.actions[:, 0], episode.actions[0, 0], rtol=1e-6)
        speed = min(SLOW_SPEEDS, key=lambda s: abs(s - episode.actions[0, 0]))
        assert episode.actions[0, 0] == pytest.approx(speed, rel=1e-6)
        assert episode.infos["is_success"][-1]
        speeds.add(speed)
    assert len(speeds) > 1


def test_no_episode_reaches_the_goal_faster_than_the_demonstrator():
    # Bound: every goal point has x >= 0.6 and no step moves x by more than MAX_SPEED, from anywhere, with any action.
    env = NavigationEnv()
    rng = np.random.default_rng(0)
    for _ in range(500):
        env.reset(options={"position": (rng.uniform(-0.9, -0.1), rng.uniform(-0.9, 0.9))})
        before = env.position
        env.step(rng.uniform(-3.0, 3.0, size=2).astype(np.float32))  # outside the box too: clipped
        assert abs(env.position[0] - before[0]) <= MAX_SPEED + 1e-12
    goal_angles = np.linspace(0.0, 2 * np.pi, 1000)
    assert (GOAL_POSITION[0] + GOAL_RADIUS * np.cos(goal_angles)).min() >= GOAL_POSITION[0] - GOAL_RADIUS - 1e-12
    bound = int(np.ceil(round((GOAL_POSITION[0] - GOAL_RADIUS - START_POSITION[0]) / MAX_SPEED, 9)))
    assert minimum_steps_to_goal() == bound == 26
    assert optimal_return() == STEP_REWARD * (bound - 1)

    # The demonstrator meets the bound through either slit: nav-opt's episodes are optimal.
    env = gym.make(NAVIGATION_ENV_ID)
    for slit in range(len(SLIT_CENTERS_Y)):
        rewards = _demonstration_rewards(env, slit)
        assert len(rewards) == bound and sum(rewards) == optimal_return()


def _demonstration_rewards(env: gym.Env, slit: int, x_speed: float = 1.0) -> list[float]:
    """The rewards of the noiseless demonstrator's episode through ``slit`` (which must reach the goal), its x
    action scaled by ``x_speed``."""
    demonstrator = NavigationDemonstrator()
    demonstrator.reset(slit=slit)
    obs, _ = env.reset(seed=0)
    rewards, done = [], False
    while not done:
        action = demonstrator(obs) * np.array([x_speed, 1.0], dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(float(reward))
        done = terminated or truncated
    assert info["is_success"]
    return rewards


@pytest.mark.parametrize("env_id, slack", [(NAVIGATION_ENV_ID, 0.0), (NAVIGATION_V1_ENV_ID, GOAL_SLACK_STEPS)])
def test_env_versions_share_the_optimum_and_differ_only_in_its_slack(env_id, slack):
    env = gym.make(env_id)
    radius = env.unwrapped.goal_radius
    assert minimum_steps_to_goal(radius) == 26 and optimal_return(radius) == optimal_return() == -25.0
    assert goal_slack_steps(radius) == pytest.approx(slack)
    for slit in range(len(SLIT_CENTERS_Y)):
        assert len(_demonstration_rewards(env, slit)) == 26
        # x at 0.99 of the bound loses a quarter of a step over the episode: a 27th step without slack, none with.
        assert len(_demonstration_rewards(env, slit, x_speed=0.99)) == (26 if slack >= 0.25 else 27)


def test_goal_radius_must_leave_the_disc_clear_of_the_wall():
    for radius in (0.0, -0.1, GOAL_POSITION[0]):
        with pytest.raises(ValueError, match="goal_radius must be in"):
            NavigationEnv(goal_radius=radius)


def test_v2_datasets_are_recorded_in_the_slack_env_and_nav_opt_keeps_its_episodes(minari_dir):
    assert {navigation_env_id(d) for d in NAVIGATION_DATASET_IDS} == {NAVIGATION_ENV_ID}
    assert {navigation_env_id(d) for d in NAVIGATION_V2_DATASET_IDS} == {NAVIGATION_V1_ENV_ID}
    with pytest.raises(ValueError, match=r"Unknown navigation dataset 'navigation/opt-v3'.*navigation/opt-v2"):
        navigation_env_id("navigation/opt-v3")
    v1 = build_navigation_dataset(NAVIGATION_OPT, n_episodes=4, seed=0)
    v2 = build_navigation_dataset(NAVIGATION_OPT.replace("-v1", "-v2"), n_episodes=4, seed=0)
    assert v2.recover_environment().spec.id == NAVIGATION_V1_ENV_ID
    assert v2.recover_environment(eval_env=True).unwrapped.goal_radius == GOAL_RADIUS + GOAL_SLACK_STEPS * MAX_SPEED
    # The optimal demonstrations are the same 26 steps in both versions: the slack changes no optimal episode.
    for a, b in zip(v1.iterate_episodes(), v2.iterate_episodes(), strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        assert len(b) == 26


def test_retired_v0_ids_name_their_replacement(minari_dir):
    env = gym.make(NAVIGATION_ENV_ID)
    for dataset_id in NAVIGATION_DATASET_IDS:
        old = dataset_id.replace("-v1", "-v0")
        with pytest.raises(DatasetError, match=f"'{old}' is a retired version.*Fix: use '{dataset_id}'"):
            load_offline_data(old, env.observation_space, env.action_space)
    assert not any(minari_dir.iterdir()), "a retired id must not be built"


def test_all_datasets_registered_with_builders(minari_dir):
    for dataset_id in NAVIGATION_DATASET_IDS + NAVIGATION_V2_DATASET_IDS:
        assert callable(get_dataset_builder(dataset_id))
    dataset = get_dataset_builder(NAVIGATION_OPT)()
    assert dataset.total_episodes == DEFAULT_N_EPISODES
    with pytest.raises(ValueError, match="Unknown navigation dataset"):
        build_navigation_dataset("navigation/unknown-v0")


class StraightAhead:
    """Full speed towards +x from the start, at y = 0: straight into the wall between the slits."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.tile(np.array([1.0, 0.0], dtype=np.float32), (len(observation), 1)), state


def test_evaluation_callback_sees_where_each_episode_ends():
    from stable_baselines3.common.monitor import Monitor

    from sb3_coql.common.evaluation import evaluate_with_success

    ends, steps = [], []

    def record(local_vars, _globals):
        steps.append(local_vars["current_lengths"][0])
        if local_vars["done"]:
            ends.append(local_vars["info"]["terminal_observation"])

    env = Monitor(gym.make(NAVIGATION_ENV_ID))
    result = evaluate_with_success(StraightAhead(), env, n_eval_episodes=2, callback=record)
    assert not result.successes.any() and len(ends) == 2
    # Each episode stops on the wall's near face, at y = 0, after the steps it took to get there.
    for end in ends:
        assert end[0] == pytest.approx(-WALL_HALF_THICKNESS, abs=1e-5) and end[1] == 0.0
    assert len(steps) == int(result.lengths.sum())
