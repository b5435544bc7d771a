"""
The behaviour every algorithm of the package owes its users, checked for each case of ALGORITHM_CASES
(tests/algorithm_cases.py): a new algorithm gets the whole suite by adding one line there.

Learning on the good/bad task, save/load, batched and seeded predict, SB3 callbacks and logging, a loaded
model's dataset, errors on bad input, divergence, and the sampling cost of every diffusion policy. What a
long run relies on (resuming, determinism, devices, damaged files) is in tests/test_reliability.py.
"""

import hashlib

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

from sb3_coql.datasets.offline_data import DatasetError
from tests.algorithm_cases import OBSERVATIONS, AlgorithmCase, CallCounter, assert_same_rollout, cases
from tests.good_bad import GOOD_RADIUS, GoodBadEnv, fraction_good, good_action

# Share of rewarded actions that a method which improves on the data must reach on the good/bad task ...
IMPROVEMENT_THRESHOLD = 0.85
# ... and by how much it must beat the data's share (half), which a cloning method must not.
IMPROVEMENT_MARGIN = 0.3
TRAINING_STEPS = 1500
N_CLONING_OBSERVATIONS = 1000  # stochastic actions are compared on many observations, so noise does not decide


# --- learning -----------------------------------------------------------------------------------------


def _near(actions: np.ndarray, targets: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(actions - targets, axis=1) < GOOD_RADIUS))


@pytest.mark.parametrize("algorithm", cases(chunked=False))
def test_learns_better_than_the_data_or_clones_it(algorithm: AlgorithmCase, good_bad_env, good_bad_dataset):
    """
    Half the dataset's actions are rewarded: a method that improves on the data must choose rewarded actions far
    more often; one that clones it must choose good and bad actions about as often as the data does.
    """
    model = algorithm.make(good_bad_env, good_bad_dataset)
    model.learn(TRAINING_STEPS)
    data_share = good_bad_dataset["rewards"].mean()
    if not algorithm.clones_the_data:
        assert fraction_good(model) >= max(IMPROVEMENT_THRESHOLD, data_share + IMPROVEMENT_MARGIN)
        return
    # Cloning reads no reward: its samples land near the good and the bad actions alike. (Its deterministic action,
    # the densest of N samples, follows whichever mode the policy drew more tightly, which no reward decides.)
    observations = np.random.default_rng(7).uniform(-1, 1, (N_CLONING_OBSERVATIONS, 2)).astype(np.float32)
    actions, _ = model.predict(observations)
    near_good, near_bad = _near(actions, good_action(observations)), _near(actions, -good_action(observations))
    assert fraction_good(model, deterministic=False) <= data_share + 0.1
    assert abs(near_good - near_bad) < 0.15 and near_bad > 0.2, (near_good, near_bad)


def test_training_never_modifies_the_dataset(algorithm: AlgorithmCase, good_bad_env, algorithm_dataset):
    def digest(dataset: dict[str, np.ndarray]) -> str:
        parts = (key.encode() + array.tobytes() for key, array in sorted(dataset.items()))
        return hashlib.sha256(b"".join(parts)).hexdigest()

    before = digest(algorithm_dataset)
    algorithm.make(good_bad_env, algorithm_dataset).learn(20)
    assert digest(algorithm_dataset) == before


# --- save and load ------------------------------------------------------------------------------------


def test_save_load_predicts_exactly_the_same(algorithm: AlgorithmCase, tmp_path, good_bad_env, algorithm_dataset):
    """Loaded without env or dataset: the same networks (EMA and target copies included), settings and predictions."""
    model = algorithm.make(good_bad_env, algorithm_dataset)
    model.learn(20)
    # Moves the sampling generator away from its seed (its state must be saved), and leaves a chunked model
    # with a half-executed chunk in the state, which the loaded model must carry on from.
    _, state = model.predict(OBSERVATIONS)
    model.save(tmp_path / algorithm.id)
    loaded = algorithm.algo_class.load(tmp_path / algorithm.id)
    assert loaded.policy_kwargs == model.policy_kwargs
    assert (loaded.chunk_size, loaded.n_action_steps) == (model.chunk_size, model.n_action_steps)
    # The update counter schedules Diffusion-QL's and EDP's EMA actor.
    assert (loaded.num_timesteps, loaded._n_updates) == (model.num_timesteps, model._n_updates) == (20, 20)
    saved_state, loaded_state = model.policy.state_dict(), loaded.policy.state_dict()
    assert saved_state.keys() == loaded_state.keys()
    for key, tensor in saved_state.items():
        assert th.equal(loaded_state[key], tensor), key
    assert_same_rollout(loaded, model, state)


def test_a_loaded_model_trains_on_only_once_given_its_dataset(
    algorithm: AlgorithmCase, tmp_path, good_bad_env, algorithm_dataset
):
    """The dataset is not saved with the model: training a loaded model asks for it, then continues the count."""
    model = algorithm.make(good_bad_env, algorithm_dataset)
    model.learn(10)
    model.save(tmp_path / algorithm.id)
    without_dataset = algorithm.algo_class.load(tmp_path / algorithm.id, env=good_bad_env)
    with pytest.raises(DatasetError, match="no dataset to train on"):
        without_dataset.learn(5)
    loaded = algorithm.algo_class.load(tmp_path / algorithm.id, env=good_bad_env, dataset=algorithm_dataset)
    loaded.learn(5, reset_num_timesteps=False)
    assert loaded.num_timesteps == 15


# --- predict ------------------------------------------------------------------------------------------


def test_batched_predict_over_a_vec_env(algorithm: AlgorithmCase, algorithm_dataset):
    vec_env = make_vec_env(GoodBadEnv, n_envs=4)
    model = algorithm.make(vec_env, algorithm_dataset)
    for deterministic in (True, False):
        actions, state = model.predict(vec_env.reset(), deterministic=deterministic)
        assert actions.shape == (4, 2) and np.all(np.abs(actions) <= 1)
        if algorithm.chunked:  # one queue per env
            assert state[0].shape == (4, model.chunk_size, 2) and state[1].tolist() == [model.n_action_steps - 1] * 4
    single, _ = model.predict(vec_env.reset()[0])
    assert single.shape == (2,)


def test_seeded_predictions_repeat(algorithm: AlgorithmCase, good_bad_env, algorithm_dataset):
    model = algorithm.make(good_bad_env, algorithm_dataset)
    observation = np.array([0.2, -0.4], np.float32)
    model.set_random_seed(3)
    first = [model.predict(observation)[0] for _ in range(3)]
    model.set_random_seed(3)
    again = [model.predict(observation)[0] for _ in range(3)]
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first[0], first[1]), "stochastic predictions should vary between calls"


@pytest.mark.parametrize("algorithm", cases(chunked=True))
def test_a_chunked_model_executes_its_chunk_one_action_per_call(
    algorithm: AlgorithmCase, good_bad_env, good_bad_episodes
):
    """The networks see the flat chunk of H actions; predict returns one and keeps the rest in its state."""
    model = algorithm.make(good_bad_env, good_bad_episodes)
    model.learn(3)
    assert model.policy.action_dim == model.actor.action_dim == model.chunk_size * 2
    action, state = model.predict(OBSERVATIONS[0])
    assert action.shape == (2,) and state[0].shape == (1, model.chunk_size, 2) and state[1].tolist() == [1]


# --- SB3 callbacks and logging ------------------------------------------------------------------------


def test_callbacks_fire_every_gradient_step_and_can_stop(
    algorithm: AlgorithmCase, tmp_path, good_bad_env, algorithm_dataset
):
    class StopAt(BaseCallback):
        def __init__(self, stop_at: int):
            super().__init__()
            self.stop_at = stop_at

        def _on_step(self) -> bool:
            return self.n_calls < self.stop_at

    model = algorithm.make(good_bad_env, algorithm_dataset)
    eval_env = Monitor(GoodBadEnv())
    eval_callback = EvalCallback(eval_env, eval_freq=10, n_eval_episodes=3, log_path=str(tmp_path / "eval"))
    checkpoints = CheckpointCallback(save_freq=10, save_path=str(tmp_path / "ckpt"), name_prefix=algorithm.id)
    stopper = StopAt(25)
    model.learn(100, callback=[eval_callback, checkpoints, stopper], progress_bar=True)
    assert model.num_timesteps == 25 and stopper.n_calls == 25
    assert eval_callback.evaluations_timesteps == [10, 20]
    assert (tmp_path / "eval" / "evaluations.npz").exists()
    names = [f"{algorithm.id}_10_steps.zip", f"{algorithm.id}_20_steps.zip"]
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == names
    algorithm.algo_class.load(tmp_path / "ckpt" / names[-1]).predict(np.zeros(2, np.float32))


# Logged beside the losses: SB3's learning rate, the update count, and the actor's decayed rate where it decays.
NOT_LOSSES = {"learning_rate", "n_updates", "actor_learning_rate"}


def test_logger_writes_every_loss_and_learning_continues(
    algorithm: AlgorithmCase, tmp_path, good_bad_env, algorithm_dataset
):
    """csv and TensorBoard: the case's losses (and no others), every log_interval steps, across two learn calls."""
    model = algorithm.make(good_bad_env, algorithm_dataset)
    model.set_logger(configure(str(tmp_path), ["csv", "tensorboard"]))
    model.learn(20, log_interval=10)
    model.learn(20, log_interval=10, reset_num_timesteps=False)
    assert model.num_timesteps == 40
    header, *rows = (tmp_path / "progress.csv").read_text().splitlines()
    columns = header.split(",")
    logged = {column.removeprefix("train/") for column in columns if column.startswith("train/")} - NOT_LOSSES
    assert logged == set(algorithm.losses)
    steps = [int(float(row.split(",")[columns.index("time/gradient_steps")])) for row in rows]
    assert steps == [10, 20, 30, 40]
    assert any(p.name.startswith("events.out.tfevents") for p in tmp_path.iterdir())


@pytest.mark.parametrize("algorithm", cases(decays_actor_lr=True))
def test_the_actor_learning_rate_decays_and_the_critics_keep_theirs(
    algorithm: AlgorithmCase, tmp_path, good_bad_env, algorithm_dataset
):
    """The cosine decay reaches the actor only, and is logged."""
    # A horizon of 20 gradient steps: the last of the 20 steps runs at 0.6% of learning_rate.
    model = algorithm.make(good_bad_env, algorithm_dataset, actor_lr_decay=True, actor_lr_decay_steps=20)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(20, log_interval=10)
    assert 0 < model.actor.optimizer.param_groups[0]["lr"] < 0.01 * model.learning_rate
    if model.policy.use_critic:
        assert model.critic.optimizer.param_groups[0]["lr"] == model.learning_rate
        assert model.value_net.optimizer.param_groups[0]["lr"] == model.learning_rate
    assert "train/actor_learning_rate" in (tmp_path / "progress.csv").read_text().splitlines()[0]


# --- errors -------------------------------------------------------------------------------------------


def test_a_diverging_loss_stops_training_and_the_last_checkpoint_loads(
    algorithm: AlgorithmCase, tmp_path, good_bad_env, algorithm_dataset
):
    """Poisoned actions after step 10 make the losses non-finite: the error names the loss and the step."""

    class PoisonActions(BaseCallback):
        def _on_step(self) -> bool:
            if self.n_calls == 10:
                self.model.offline_buffer.actions.fill_(float("inf"))
            return True

    model = algorithm.make(good_bad_env, algorithm_dataset)
    checkpoints = CheckpointCallback(save_freq=5, save_path=str(tmp_path), name_prefix=algorithm.id)
    with pytest.raises(FloatingPointError, match=r"became (nan|inf) at gradient step 11") as diverged:
        model.learn(50, callback=[checkpoints, PoisonActions()])
    # rl_zoo3's --optimize prunes a trial on ValueError; any other error stops the whole worker.
    assert isinstance(diverged.value, ValueError)
    last = algorithm.algo_class.load(tmp_path / f"{algorithm.id}_10_steps.zip")
    action, _ = last.predict(np.zeros(2, np.float32), deterministic=True)
    assert np.all(np.isfinite(action))


def test_a_discrete_action_space_is_refused(algorithm: AlgorithmCase, algorithm_dataset):
    with pytest.raises(DatasetError, match="continuous Box action space"):
        algorithm.make(gym.make("CartPole-v1"), algorithm_dataset)


def test_a_dataset_that_does_not_match_the_env_is_refused(algorithm: AlgorithmCase, algorithm_dataset):
    with pytest.raises(DatasetError, match=r"\(3,\)"):  # Pendulum's observations; the data's have 2 dimensions
        algorithm.make(gym.make("Pendulum-v1"), algorithm_dataset)


def test_nan_in_the_dataset_is_reported_with_count_and_place(algorithm: AlgorithmCase, good_bad_env, algorithm_dataset):
    broken = dict(algorithm_dataset, rewards=algorithm_dataset["rewards"].copy())
    broken["rewards"][[7, 9]] = np.nan
    with pytest.raises(DatasetError, match=r"rewards.*2.*7"):
        algorithm.make(good_bad_env, broken)


@pytest.mark.parametrize("algorithm", cases(chunked=True))
def test_n_action_steps_cannot_exceed_the_chunk(algorithm: AlgorithmCase, good_bad_env, good_bad_episodes):
    with pytest.raises(ValueError, match="n_action_steps"):
        algorithm.make(good_bad_env, good_bad_episodes, chunk_size=2, n_action_steps=3)


def test_without_env_the_env_is_recovered_from_a_minari_dataset(algorithm: AlgorithmCase, good_bad_minari):
    model = algorithm.make(None, good_bad_minari)
    assert model.get_env() is not None
    assert model.observation_space.shape == (2,) and model.action_space.shape == (2,)
    model.learn(2)


# --- the sampling cost of diffusion policies ----------------------------------------------------------


def _candidates_per_observation(model, deterministic: bool) -> int:
    """N, except for a policy without a critic sampling stochastically: one sample (its arg-max: the densest of N)."""
    return model.policy.n_action_samples if model.policy.use_critic or deterministic else 1


@pytest.mark.parametrize("algorithm", cases(diffusion=True))
def test_predict_samples_every_observation_in_one_batched_pass(
    algorithm: AlgorithmCase, good_bad_env, algorithm_dataset
):
    """16 observations: the chain's denoiser calls, each on all 16 x N candidates at once (one call for Q)."""
    model = algorithm.make(good_bad_env, algorithm_dataset)
    steps = model.policy.n_inference_steps
    # A model built without n_inference_steps samples its whole chain (EDP's cap of 15 is above the suite's T = 5).
    assert steps == model.policy.n_diffusion_steps
    for deterministic in (True, False):
        actor = CallCounter(model.actor)
        model.predict(np.zeros((16, 2), np.float32), deterministic=deterministic)
        candidates = _candidates_per_observation(model, deterministic)
        assert actor.calls == steps and actor.rows == steps * 16 * candidates, deterministic
    if model.policy.use_critic:
        # The fused critics see (n_critics, rows, features + actions): every twin, every candidate, one pass.
        critic = CallCounter(model.critic_target.q_networks, row_dim=1)
        model.predict(np.zeros((16, 2), np.float32), deterministic=True)
        assert critic.calls == 1 and critic.rows == 16 * candidates


def _with_inference_steps(algorithm: AlgorithmCase, n_inference_steps: int) -> dict:
    """EDP takes n_inference_steps as its own argument (it also sets its critic's target); the others, the policy."""
    if "n_inference_steps" in algorithm.constructor_arguments:
        return {"n_inference_steps": n_inference_steps}
    return {"policy_kwargs": {"n_inference_steps": n_inference_steps}}


@pytest.mark.parametrize("algorithm", cases(diffusion=True))
def test_fewer_inference_steps_are_saved_and_can_be_changed_after_loading(
    algorithm: AlgorithmCase, tmp_path, good_bad_env, algorithm_dataset
):
    """n_inference_steps sets predict's denoiser calls (DDIM), is saved with the model, and can be changed on it."""
    model = algorithm.make(good_bad_env, algorithm_dataset, **_with_inference_steps(algorithm, 3))
    actor = CallCounter(model.actor)
    actions, _ = model.predict(np.zeros((5, 2), np.float32), deterministic=True)
    assert actor.calls == 3 and actions.shape == (5, 2) and np.all(np.abs(actions) <= 1)

    model.save(tmp_path / algorithm.id)
    loaded = algorithm.algo_class.load(tmp_path / algorithm.id, env=good_bad_env)
    assert loaded.policy.n_inference_steps == 3
    loaded.policy.n_inference_steps = 2
    actor = CallCounter(loaded.actor)
    loaded.predict(np.zeros((5, 2), np.float32), deterministic=True)
    assert actor.calls == 2
    n_steps = loaded.policy.n_diffusion_steps
    loaded.policy.n_inference_steps = None  # back to the whole chain (EDP's cap of 15 is above the suite's T = 5)
    assert loaded.policy.n_inference_steps == n_steps
    with pytest.raises(ValueError, match=f"n_inference_steps must be between 1 and n_diffusion_steps={n_steps}"):
        loaded.policy.n_inference_steps = n_steps + 1
