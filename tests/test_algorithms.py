"""The behaviour every algorithm of the package owes its users, checked for each one: a new algorithm
gets the whole suite by adding one line to ALGORITHM_CASES."""

import hashlib

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_coql import EDP, IDQL, IQL, CoQL, DiffusionBC, DiffusionQL
from tests.good_bad import SMALL_NETWORKS, GoodBadEnv, fraction_good

# (id, class, constructor arguments beyond the shared test settings)
ALGORITHM_CASES = [
    ("coql", CoQL, {}),
    ("coql-no-consistent-critic", CoQL, {"consistent_critic": False}),
    # IDQL's policy is plain behaviour cloning: at 1e-3 its samples are still blurry after 1500 steps.
    ("idql", IDQL, {"learning_rate": 3e-3, "actor_lr_decay": False}),
    ("iql", IQL, {}),
    # Q-gradient methods: a large eta drives actions past the good ones, where the critic keeps rising
    # towards the corner of the box; the original papers tune eta per dataset (0.005 to 4.5).
    ("diffusion_ql", DiffusionQL, {"learning_rate": 3e-3, "eta": 0.05}),
    ("edp-td3bc", EDP, {"learning_rate": 3e-3, "eta": 0.05, "n_diffusion_steps": 5, "beta_schedule": "vp"}),
    ("edp-iql", EDP, {"policy_improvement": "iql", "n_diffusion_steps": 5, "beta_schedule": "vp"}),
    ("diffusion_bc", DiffusionBC, {}),
]
# Methods that clone the data: they must not beat it on the good/bad task.
CLONING_METHODS = {"diffusion_bc"}
# Share of rewarded actions that a method which improves on the data must reach on the good/bad task.
IMPROVEMENT_THRESHOLD = 0.85
TRAINING_STEPS = 1500


def make_model(algo_class, env, dataset, **kwargs):
    settings = {"policy_kwargs": SMALL_NETWORKS, "batch_size": 128, "learning_rate": 1e-3, "seed": 0}
    settings.update(kwargs)
    return algo_class("MlpPolicy", env, dataset=dataset, **settings)


@pytest.fixture(params=ALGORITHM_CASES, ids=[case[0] for case in ALGORITHM_CASES])
def algorithm(request):
    return request.param


def test_learns_better_than_the_data(algorithm, good_bad_env, good_bad_dataset):
    name, algo_class, kwargs = algorithm
    model = make_model(algo_class, good_bad_env, good_bad_dataset, **kwargs)
    model.learn(TRAINING_STEPS)
    if name in CLONING_METHODS:
        assert fraction_good(model) < IMPROVEMENT_THRESHOLD
    else:
        assert fraction_good(model) >= IMPROVEMENT_THRESHOLD > good_bad_dataset["rewards"].mean()


def test_save_load_predicts_exactly_the_same(algorithm, tmp_path, good_bad_env, good_bad_dataset):
    name, algo_class, kwargs = algorithm
    model = make_model(algo_class, good_bad_env, good_bad_dataset, **kwargs)
    model.learn(20)
    observations = np.random.default_rng(0).uniform(-1, 1, (5, 2)).astype(np.float32)
    model.predict(observations)  # moves the sampling generator away from its seed: its state must be saved
    model.save(tmp_path / name)
    loaded = algo_class.load(tmp_path / name)  # no env, no dataset
    for deterministic in (True, False):
        expected, _ = model.predict(observations, deterministic=deterministic)
        actual, _ = loaded.predict(observations, deterministic=deterministic)
        np.testing.assert_array_equal(actual, expected)
    saved_state, loaded_state = model.policy.state_dict(), loaded.policy.state_dict()
    assert saved_state.keys() == loaded_state.keys()
    for key, tensor in saved_state.items():
        th.testing.assert_close(loaded_state[key], tensor, msg=key)


def test_batched_predict_over_a_vec_env(algorithm, good_bad_dataset):
    name, algo_class, kwargs = algorithm
    vec_env = make_vec_env(GoodBadEnv, n_envs=4)
    model = make_model(algo_class, vec_env, good_bad_dataset, **kwargs)
    observations = vec_env.reset()
    actions, _ = model.predict(observations, deterministic=True)
    assert actions.shape == (4, 2) and np.all(np.abs(actions) <= 1)
    single = np.stack([model.predict(obs, deterministic=True)[0] for obs in observations])
    assert single.shape == actions.shape


def test_a_diverging_loss_stops_training_and_the_last_checkpoint_loads(algorithm, tmp_path, good_bad_env, good_bad_dataset):
    """Poisoned actions after step 10 make the losses non-finite: the error names the loss and the step."""
    name, algo_class, kwargs = algorithm

    class PoisonActions(BaseCallback):
        def _on_step(self) -> bool:
            if self.n_calls == 10:
                self.model.replay_buffer.actions.fill_(float("inf"))
            return True

    model = make_model(algo_class, good_bad_env, good_bad_dataset, **kwargs)
    checkpoints = CheckpointCallback(save_freq=5, save_path=str(tmp_path), name_prefix=name)
    with pytest.raises(FloatingPointError, match=r"became (nan|inf) at gradient step 11") as diverged:
        model.learn(50, callback=[checkpoints, PoisonActions()])
    # rl_zoo3's --optimize prunes a trial on ValueError; any other error stops the whole worker.
    assert isinstance(diverged.value, ValueError)
    last = algo_class.load(tmp_path / f"{name}_10_steps.zip")
    action, _ = last.predict(np.zeros(2, np.float32), deterministic=True)
    assert np.all(np.isfinite(action))


def test_training_never_modifies_the_dataset(algorithm, good_bad_env, good_bad_dataset):
    name, algo_class, kwargs = algorithm

    def digest(dataset: dict[str, np.ndarray]) -> str:
        return hashlib.sha256(b"".join(key.encode() + array.tobytes() for key, array in sorted(dataset.items()))).hexdigest()

    before = digest(good_bad_dataset)
    model = make_model(algo_class, good_bad_env, good_bad_dataset, **kwargs)
    model.learn(20)
    assert digest(good_bad_dataset) == before
