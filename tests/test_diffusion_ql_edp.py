"""Diffusion-QL and EDP: policy improvement on the good/bad task, exact save/load (Diffusion-QL's EMA actor
included), and the cost of one update in denoiser evaluations as T grows."""

import numpy as np
import pytest
import torch as th

from sb3_coql.diffusion_ql import DiffusionQL
from sb3_coql.diffusion_ql.diffusion_ql import max_q_backup
from sb3_coql.edp import EDP

from tests.good_bad import SMALL_NETWORKS, fraction_good

TD3BC = {"policy_improvement": "td3bc"}
IQL = {"policy_improvement": "iql"}
VARIANTS = [
    pytest.param(DiffusionQL, {}, id="diffusion_ql"),
    pytest.param(EDP, TD3BC, id="edp_td3bc"),
    pytest.param(EDP, IQL, id="edp_iql"),
]


def make_model(algorithm, env, dataset, **kwargs):
    kwargs.setdefault("policy_kwargs", SMALL_NETWORKS)
    kwargs.setdefault("batch_size", 128)
    kwargs.setdefault("learning_rate", 1e-3)
    kwargs.setdefault("n_diffusion_steps", 5)
    kwargs.setdefault("beta_schedule", "vp")
    return algorithm("MlpPolicy", env, dataset=dataset, seed=0, **kwargs)


class CallCounter:
    """Counts forward calls of a module and the rows they evaluate."""

    def __init__(self, module: th.nn.Module):
        self.calls = 0
        self.rows = 0
        module.register_forward_hook(self._count)

    def _count(self, _module, inputs, _output) -> None:
        self.calls += 1
        self.rows += inputs[0].shape[0]


def denoiser_calls_per_update(model) -> tuple[int, int]:
    """(calls of the trained actor, calls of the EMA actor) in one gradient step."""
    model._setup_learn(1)
    actor = CallCounter(model.actor)
    target = CallCounter(model.actor_target) if model.policy.use_actor_target else None
    model.train(gradient_steps=1, batch_size=16)
    return actor.calls, 0 if target is None else target.calls


def test_diffusion_ql_update_cost_grows_with_T(good_bad_env, good_bad_dataset):
    """1 denoising-loss call + the T-step chain with gradients, and T calls of the EMA actor for the target."""
    calls = {}
    for n_steps in (5, 20):
        model = make_model(DiffusionQL, good_bad_env, good_bad_dataset, n_diffusion_steps=n_steps)
        calls[n_steps] = denoiser_calls_per_update(model)
    assert calls[5] == (1 + 5, 5)
    assert calls[20] == (1 + 20, 20)
    assert sum(calls[20]) / sum(calls[5]) == pytest.approx(20 / 5, rel=0.1)


@pytest.mark.parametrize("variant", [TD3BC, IQL], ids=["td3bc", "iql"])
def test_edp_update_cost_is_the_same_for_any_T(good_bad_env, good_bad_dataset, variant):
    """One actor call with gradients; the EMA actor's target actions take n_sampling_steps calls, whatever T."""
    n_sampling_steps = 5
    calls = {}
    for n_steps in (5, 20):
        model = make_model(
            EDP, good_bad_env, good_bad_dataset, n_diffusion_steps=n_steps, n_sampling_steps=n_sampling_steps, **variant
        )
        calls[n_steps] = denoiser_calls_per_update(model)
    expected_target_calls = n_sampling_steps if variant == TD3BC else 0
    assert calls[5] == calls[20] == (1, expected_target_calls)


def test_edp_predicts_in_n_sampling_steps_when_T_is_long(good_bad_env, good_bad_dataset):
    model = make_model(
        EDP, good_bad_env, good_bad_dataset, n_diffusion_steps=100, n_sampling_steps=4, n_action_samples=3
    )
    actor = CallCounter(model.actor)
    actions, _ = model.predict(np.zeros((7, 2), np.float32), deterministic=True)
    assert actor.calls == 4 and actor.rows == 4 * 7 * 3
    assert actions.shape == (7, 2) and np.all(np.abs(actions) <= 1)


def test_ddim_recovers_the_action_an_exact_denoiser_implies(good_bad_env, good_bad_dataset):
    """With the true noise of a fixed clean action, every DDIM step re-noises the same x_0: it lands on it."""
    schedule = make_model(EDP, good_bad_env, good_bad_dataset, n_diffusion_steps=50).policy.schedule
    clean = th.tensor([[0.3, -0.7]])

    def exact_denoiser(noisy, t, _features):
        return (noisy - schedule.sqrt_alphas_cumprod[t, None] * clean) / schedule.sqrt_one_minus_alphas_cumprod[t, None]

    sampled = schedule.ddim_sample(exact_denoiser, th.zeros(6, 2), 2, n_inference_steps=7)
    th.testing.assert_close(sampled, clean.expand(6, 2))


# The TD3-style methods lean on behaviour cloning, whose samples are still blurry after 1500 steps at 1e-3
# (as IDQL's in tests/test_algorithms.py). Their Q term is normalised by |Q| but not by how steeply Q varies:
# here Q spans its whole range across the action box and rises past the good actions towards the box's
# corner, where it extrapolates. Diffusion-QL's eta = 1 and EDP's 2 drive the actions there (measured, seed 0,
# lr 1e-3: fraction_good 0.00 for both at 1500 steps; EDP 0.99 after 5000, Diffusion-QL 0.67 after 3000), so
# they get a small eta here, as Diffusion-QL itself tunes eta per dataset from 0.005 (Kitchen) to 4.5 (AntMaze).
TD3_STYLE_SETTINGS = {"learning_rate": 3e-3, "eta": 0.05}
IMPROVEMENT_CASES = [
    pytest.param(DiffusionQL, TD3_STYLE_SETTINGS, id="diffusion_ql"),
    pytest.param(EDP, {**TD3BC, **TD3_STYLE_SETTINGS}, id="edp_td3bc"),
    pytest.param(EDP, IQL, id="edp_iql"),
]
IMPROVEMENT_THRESHOLD = 0.85
TRAINING_STEPS = 1200


@pytest.mark.parametrize(("algorithm", "settings"), IMPROVEMENT_CASES)
def test_policy_improves_on_half_bad_data(good_bad_env, good_bad_dataset, algorithm, settings):
    """Half the dataset's actions are rewarded: the policy's actions must be rewarded far more often than that."""
    model = make_model(algorithm, good_bad_env, good_bad_dataset, **settings)
    model.learn(TRAINING_STEPS)
    assert fraction_good(model) >= IMPROVEMENT_THRESHOLD > good_bad_dataset["rewards"].mean() + 0.3


def train_with_moving_ema(algorithm, env, dataset, variant):
    # The EMA starts at once so that the saved EMA actor differs from both the actor and its initial weights.
    model = make_model(algorithm, env, dataset, step_start_ema=0, update_ema_every=1, **variant)
    model.learn(20)
    if model.policy.use_actor_target:
        assert not th.equal(model.actor_target.net[0].weight, model.actor.net[0].weight)
    return model


@pytest.mark.parametrize(("algorithm", "variant"), VARIANTS)
def test_save_load_predicts_exactly_the_same(tmp_path, good_bad_env, good_bad_dataset, algorithm, variant):
    model = train_with_moving_ema(algorithm, good_bad_env, good_bad_dataset, variant)
    model.save(tmp_path / "model")
    loaded = algorithm.load(tmp_path / "model")  # no env, no dataset
    observations = np.random.default_rng(0).uniform(-1, 1, (7, 2)).astype(np.float32)
    for deterministic in (True, False):
        expected, _ = model.predict(observations, deterministic=deterministic)
        actual, _ = loaded.predict(observations, deterministic=deterministic)
        np.testing.assert_array_equal(actual, expected)
    assert loaded.policy.use_actor_target == model.policy.use_actor_target
    assert loaded._n_updates == model._n_updates == 20, "the update counter schedules the EMA"
    loaded_state = loaded.policy.state_dict()
    assert set(loaded_state) == set(model.policy.state_dict())
    for name, tensor in model.policy.state_dict().items():
        th.testing.assert_close(loaded_state[name], tensor, rtol=0, atol=0, msg=name)
    if model.policy.use_actor_target:
        features = model.policy.observation_features(th.as_tensor(observations))
        with th.no_grad():
            expected_targets = model.policy.sample_target_actions(features, th.Generator().manual_seed(1))
            actual_targets = loaded.policy.sample_target_actions(features, th.Generator().manual_seed(1))
        th.testing.assert_close(actual_targets, expected_targets, rtol=0, atol=0)


@pytest.mark.parametrize(("algorithm", "variant"), VARIANTS)
def test_loaded_model_predicts_and_trains_on_exactly_as_the_saved_one(
    tmp_path, good_bad_env, good_bad_dataset, algorithm, variant
):
    model = train_with_moving_ema(algorithm, good_bad_env, good_bad_dataset, variant)
    observations = np.zeros((3, 2), np.float32)
    model.predict(observations)  # moves the sampling generator away from its seed
    model.save(tmp_path / "model")
    loaded = algorithm.load(tmp_path / "model", env=good_bad_env, dataset=good_bad_dataset)
    np.testing.assert_array_equal(loaded.predict(observations)[0], model.predict(observations)[0])
    model.learn(5, reset_num_timesteps=False)
    loaded.learn(5, reset_num_timesteps=False)
    for name, tensor in model.policy.state_dict().items():
        th.testing.assert_close(loaded.policy.state_dict()[name], tensor, rtol=0, atol=0, msg=name)


def test_max_q_backup_is_the_twin_min_of_each_critic_max():
    q1 = th.tensor([[1.0], [5.0], [2.0], [0.0]])
    q2 = th.tensor([[4.0], [3.0], [1.0], [1.5]])
    # Two next states with two sampled actions each: max per critic (5, 4) and (2, 1.5), then the twin min.
    th.testing.assert_close(max_q_backup((q1, q2), n_samples=2), th.tensor([[4.0], [1.5]]))


@pytest.mark.parametrize("algorithm", [DiffusionQL, EDP])
def test_max_q_backup_samples_ten_target_actions_per_next_state(good_bad_env, good_bad_dataset, algorithm):
    model = make_model(algorithm, good_bad_env, good_bad_dataset, max_q_backup=True)
    model._setup_learn(1)
    target = CallCounter(model.actor_target)
    model.train(gradient_steps=2, batch_size=16)
    assert target.rows == 2 * model.policy.n_diffusion_steps * 16 * 10
    logged = model.logger.name_to_value
    for key in ("train/critic_loss", "train/actor_loss", "train/bc_loss", "train/q_loss"):
        assert np.isfinite(logged[key]), key


def test_unknown_policy_improvement_is_refused(good_bad_env, good_bad_dataset):
    with pytest.raises(ValueError, match="td3bc"):
        EDP("MlpPolicy", good_bad_env, dataset=good_bad_dataset, policy_improvement="crr")
