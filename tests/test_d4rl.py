"""The D4RL successors (mujoco/*, D4RL/pen/*, D4RL/kitchen/*) load by their Minari ids, Kitchen's dict observations are
flattened alike in the data and the evaluation env, normalised scores follow D4RL, and the Table 1 runner resumes."""

import json
import types

import gymnasium as gym
import gymnasium_robotics
import minari
import numpy as np
import pytest
from gymnasium import spaces

from sb3_coql import IQL
from sb3_coql.common.evaluation import d4rl_normalized_score, evaluate_d4rl
from sb3_coql.datasets import (
    D4RL_REFERENCE_SCORES,
    DatasetError,
    d4rl_task,
    load_offline_data,
    make_d4rl_env,
    reference_scores,
)
from sb3_coql.datasets.d4rl import KITCHEN_OBSERVATION_KEYS, flatten_observation_batch, observation_keys
from tests.benchmark_modules import load_benchmark

gym.register_envs(gymnasium_robotics)

HOPPER = "mujoco/hopper/medium-v0"
PEN = "D4RL/pen/human-v2"
KITCHEN = "D4RL/kitchen/mixed-v2"
KITCHEN_TASKS = ["microwave", "kettle", "bottom burner", "light switch"]
HOPPER_REFERENCE = (-20.0, 3000.0)
N_EPISODES, MAX_STEPS = 3, 30


def _collect(dataset_id: str, env: gym.Env, **create_kwargs) -> minari.MinariDataset:
    """A few short random-action episodes, episode i from reset(seed=i), stored under the real Minari id."""
    collector = minari.DataCollector(env)
    collector.action_space.seed(0)
    for episode in range(N_EPISODES):
        collector.reset(seed=episode)
        done = False
        while not done:
            _, _, terminated, truncated, _ = collector.step(collector.action_space.sample())
            done = terminated or truncated
    dataset = collector.create_dataset(dataset_id, algorithm_name="random actions", **create_kwargs)
    collector.close()
    return dataset


@pytest.fixture(scope="module")
def d4rl_successors() -> dict[str, minari.MinariDataset]:
    """Small stand-ins for the real datasets, in the test session's isolated MINARI_DATASETS_PATH."""
    return {
        HOPPER: _collect(
            HOPPER,
            gym.make("Hopper-v5", max_episode_steps=MAX_STEPS),
            ref_min_score=HOPPER_REFERENCE[0],
            ref_max_score=HOPPER_REFERENCE[1],
        ),
        # The real D4RL/pen and D4RL/kitchen store reference scores too; these do not, to prove the D4RL fallback.
        PEN: _collect(PEN, gym.make("AdroitHandPen-v1", max_episode_steps=MAX_STEPS)),
        KITCHEN: _collect(
            KITCHEN, gym.make("FrankaKitchen-v1", max_episode_steps=MAX_STEPS, tasks_to_complete=KITCHEN_TASKS)
        ),
    }


@pytest.mark.parametrize(("dataset_id", "obs_dim", "action_dim"), [(HOPPER, 11, 3), (PEN, 45, 24)])
def test_box_successors_load_by_id_with_their_env(d4rl_successors, dataset_id, obs_dim, action_dim):
    data = load_offline_data(dataset_id)
    assert data.observations.shape[1:] == (obs_dim,) and data.actions.shape[1:] == (action_dim,)
    assert data.n_episodes == N_EPISODES
    first_episode = next(d4rl_successors[dataset_id].iterate_episodes())
    np.testing.assert_allclose(
        data.observations[: len(first_episode)], first_episode.observations[:-1], rtol=1e-6, atol=1e-7
    )
    env = data.recover_env()
    observation, _ = env.reset(seed=0)
    np.testing.assert_allclose(observation, data.observations[0], rtol=1e-6, atol=1e-6)


def test_kitchen_dict_observations_become_state_then_goal(d4rl_successors):
    dataset = d4rl_successors[KITCHEN]
    dict_space = dataset.observation_space
    assert observation_keys(KITCHEN, dict_space) == KITCHEN_OBSERVATION_KEYS
    goal_dim = spaces.flatdim(dict_space["desired_goal"])
    assert goal_dim == 1 + 7 + 2 + 2  # microwave, kettle, bottom burner, light switch

    data = load_offline_data(KITCHEN)
    assert data.observations.shape[1:] == (59 + goal_dim,)
    episode = next(dataset.iterate_episodes())
    for step in (0, len(episode) - 1):
        stored = {key: _step(episode.observations[key], step) for key in dict_space}
        np.testing.assert_allclose(data.observations[step, :59], stored["observation"], rtol=1e-6, atol=1e-7)
        # The goal part is gymnasium's flattening of desired_goal; achieved_goal is not repeated.
        expected_goal = spaces.flatten(dict_space["desired_goal"], stored["desired_goal"])
        np.testing.assert_allclose(data.observations[step, 59:], expected_goal, rtol=1e-6, atol=1e-7)

    env = make_d4rl_env(KITCHEN)
    assert env.observation_space.shape == data.observations.shape[1:]
    observation, _ = env.reset(seed=0)
    np.testing.assert_allclose(observation, data.observations[0], rtol=1e-5, atol=1e-6)
    env.close()


def _step(values, step: int):
    """Step ``step`` of Minari's (possibly nested) dict of per-episode arrays."""
    return {key: _step(value, step) for key, value in values.items()} if isinstance(values, dict) else values[step]


def test_batch_flattening_matches_gymnasium_row_by_row():
    space = spaces.Dict(
        {
            "observation": spaces.Box(-1, 1, (3,)),
            "desired_goal": spaces.Dict({"b": spaces.Box(-1, 1, (2,)), "a": spaces.Box(-1, 1, (1, 2))}),
        }
    )
    space.seed(0)
    samples = [space.sample() for _ in range(4)]
    batch = {
        "observation": np.stack([s["observation"] for s in samples]),
        "desired_goal": {key: np.stack([s["desired_goal"][key] for s in samples]) for key in ("a", "b")},
    }
    flat = flatten_observation_batch(space, batch, ("observation", "desired_goal"))
    for row, sample in zip(flat, samples, strict=True):
        expected = np.concatenate(
            [sample["observation"], spaces.flatten(space["desired_goal"], sample["desired_goal"])]
        )
        np.testing.assert_array_equal(row, expected)


def test_unknown_dict_observations_are_refused_with_the_fix():
    space = spaces.Dict({"camera": spaces.Box(0, 1, (4,)), "joints": spaces.Box(0, 1, (2,))})
    with pytest.raises(DatasetError, match="FlattenObservation"):
        observation_keys("someone/robot/play-v0", space)


def test_normalised_scores_from_metadata_else_from_d4rl(d4rl_successors):
    # Hopper stores its own reference returns: they win over D4RL's.
    np.testing.assert_allclose(d4rl_normalized_score(HOPPER, np.array(HOPPER_REFERENCE)), [0.0, 100.0])
    assert reference_scores(d4rl_successors[HOPPER])[2] == "minari metadata"
    # Pen stores none: D4RL's published pen-human returns (d4rl/infos.py) are used.
    pen_random, pen_expert = D4RL_REFERENCE_SCORES["pen"]
    np.testing.assert_allclose(d4rl_normalized_score(PEN, [pen_random, (pen_random + pen_expert) / 2]), [0.0, 50.0])
    assert reference_scores(d4rl_successors[PEN]) == (pen_random, pen_expert, "d4rl infos.py")
    unknown = types.SimpleNamespace(id="someone/robot/play-v0", storage=types.SimpleNamespace(metadata={}))
    with pytest.raises(ValueError, match="ref_min_score"):
        reference_scores(unknown)  # type: ignore[arg-type]


def test_d4rl_task_of_ids():
    assert d4rl_task("mujoco/halfcheetah/medium-expert-v0") == "halfcheetah"
    assert d4rl_task("D4RL/kitchen/complete-v2") == "kitchen"
    assert d4rl_task("sb3coql/hopper/medium-replay-v0") == "hopper"
    assert d4rl_task("navigation/noisy-v1") is None
    assert d4rl_task("mujoco/humanoidstandup/simple-v0") is None


def test_kitchen_model_trains_with_recovered_env_and_scores_each_episode(d4rl_successors):
    model = IQL("MlpPolicy", None, dataset=KITCHEN, batch_size=32, seed=0, policy_kwargs={"net_arch": [32, 32]})
    assert model.observation_space.shape == (71,)
    model.learn(10)
    result = evaluate_d4rl(model, KITCHEN, n_eval_episodes=2, seed=0)
    assert result.normalized_scores is not None and result.normalized_scores.shape == (2,)
    # Kitchen's return counts completed sub-tasks out of 4 (D4RL: 0 for random, 4 for expert).
    np.testing.assert_allclose(result.normalized_scores, 100 * result.returns / 4)
    assert np.all(result.lengths == MAX_STEPS)
    again = evaluate_d4rl(model, KITCHEN, n_eval_episodes=2, seed=0)
    np.testing.assert_array_equal(again.returns, result.returns)


def test_runner_resumes_a_killed_run_and_skips_finished_ones(d4rl_successors, tmp_path, monkeypatch):
    runner = load_benchmark("d4rl_table")
    iql = runner.Configuration("IQL", "iql", {"batch_size": 32, "policy_kwargs": {"net_arch": [32, 32]}})
    run = {"steps": 30, "n_eval_episodes": 1, "checkpoint_every": 10}
    uninterrupted = runner.run_one(HOPPER, iql, 0, tmp_path / "uninterrupted", **run)

    class KilledAtStep20(runner.TrainingCheckpoint):
        def _on_step(self) -> bool:
            super()._on_step()
            if self.num_timesteps == 20:
                raise KeyboardInterrupt("killed")
            return True

    output_dir = tmp_path / "killed"
    monkeypatch.setattr(runner, "TrainingCheckpoint", KilledAtStep20)
    with pytest.raises(KeyboardInterrupt):
        runner.run_one(HOPPER, iql, 0, output_dir, **run)
    monkeypatch.undo()
    name = runner.run_name(HOPPER, iql, 0)
    assert json.loads((output_dir / name / "progress.json").read_text())["num_timesteps"] == 20
    assert not (output_dir / f"{name}.json").exists()

    resumed = runner.run_one(HOPPER, iql, 0, output_dir, **run)
    assert resumed["resumed_from_step"] == 20 and resumed["gradient_steps"] == 30
    # Continuing from the checkpoint trains exactly as the run that was never stopped.
    expected, actual = (
        IQL.load(d / name / "model.zip").get_parameters()["policy"] for d in (tmp_path / "uninterrupted", output_dir)
    )
    for key, value in expected.items():
        np.testing.assert_array_equal(actual[key].numpy(), value.numpy(), err_msg=key)
    assert resumed["returns"] == uninterrupted["returns"]
    assert not (output_dir / name / "checkpoint.zip").exists()
    # A finished run is read back, not trained again.
    assert runner.run_one(HOPPER, iql, 0, output_dir, **run) == resumed


def test_table_puts_published_numbers_only_beside_the_same_data():
    runner = load_benchmark("d4rl_table")
    configurations = (runner.Configuration("IQL", "iql"),)
    results = [
        {
            "dataset": dataset_id,
            "label": "IQL",
            "seed": seed,
            "mean_normalized_score": score,
            "gradient_steps": 10,
            "train_seconds": 1.0,
            "eval_seconds": 1.0,
        }
        for dataset_id in ("mujoco/hopper/medium-expert-v0", "sb3coql/hopper/medium-expert-v0")
        for seed, score in ((0, 40.0), (1, 60.0))
    ]
    report = runner.summarize(
        results, ["mujoco/hopper/medium-expert-v0", "sb3coql/hopper/medium-expert-v0"], configurations
    )
    successor, ours = report["rows"]
    assert successor["same_data_as_d4rl"] == "hopper-medium-expert-v2"
    assert successor["diffusion_ql_published"] == "111.1 ± 1.3"
    assert ours["same_data_as_d4rl"] is None and ours["diffusion_ql_published"] is None
    assert successor["cells"]["IQL"]["mean"] == 50.0 and successor["cells"]["IQL"]["std"] == 10.0
    table = runner.markdown_table(report)
    assert "| mujoco/hopper/medium-expert-v0 | 50.0 ± 10.0 | 111.1 ± 1.3 |" in table
    assert "| sb3coql/hopper/medium-expert-v0 | 50.0 ± 10.0 | n/a: our dataset |" in table


def test_report_only_tables_the_finished_runs_without_training(tmp_path):
    runner = load_benchmark("d4rl_table")
    dataset_id = "sb3coql/hopper/medium-expert-v0"  # not stored here: report-only must not load it
    iql = next(c for c in runner.CONFIGURATIONS if c.label == "IQL")
    for seed, score in ((0, 40.0), (2, 60.0)):
        run = {
            "dataset": dataset_id,
            "label": "IQL",
            "seed": seed,
            "mean_normalized_score": score,
            "best_normalized_score": score + 5,
            "gradient_steps": 5000,
            "eval_every": 1000,
            "train_seconds": 1.0,
            "eval_seconds": 1.0,
            "evaluations": [
                {"step": 1000, "mean_normalized_score": score + 5},
                {"step": 5000, "mean_normalized_score": score},
            ],
        }
        (tmp_path / f"{runner.run_name(dataset_id, iql, seed)}.json").write_text(json.dumps(run))
    table, figure = tmp_path / "table", tmp_path / "curves.png"
    runner.main(
        [
            "--report-only",
            "--medium",
            "--datasets",
            dataset_id,
            "--algos",
            "iql",
            "--seeds",
            "0",
            "1",
            "2",
            "--output-dir",
            str(tmp_path),
            "--table",
            str(table),
            "--figure",
            str(figure),
        ]
    )
    report = json.loads(table.with_suffix(".json").read_text())
    cell = report["rows"][0]["cells"]["IQL"]
    assert cell["seeds"] == [0, 2] and cell["mean"] == 50.0 and cell["best_mean"] == 55.0
    assert figure.is_file()


def test_runner_refuses_a_finished_run_of_another_build_of_the_dataset(d4rl_successors, tmp_path):
    runner = load_benchmark("d4rl_table")
    iql = runner.Configuration("IQL", "iql", {"batch_size": 32, "policy_kwargs": {"net_arch": [32, 32]}})
    run = {"steps": 10, "n_eval_episodes": 1}
    finished = runner.run_one(HOPPER, iql, 0, tmp_path, **run)
    assert finished["dataset_fingerprint"] == runner.dataset_fingerprint(HOPPER)
    result_path = tmp_path / f"{runner.run_name(HOPPER, iql, 0)}.json"
    result_path.write_text(json.dumps({**finished, "dataset_fingerprint": "0" * 64}))
    with pytest.raises(ValueError, match="another build of"):
        runner.run_one(HOPPER, iql, 0, tmp_path, **run)
