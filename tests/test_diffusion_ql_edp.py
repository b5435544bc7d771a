"""
What is Diffusion-QL's and EDP's own: the cost of one update in denoiser evaluations as T grows (the whole chain
with gradients for Diffusion-QL, one call for EDP), EDP's bounded sampler and its n_inference_steps default, the
EMA actor's schedule, and the max-Q backup. What every algorithm owes (learning on the good/bad task, exact
save/load and resumed runs with a moving EMA actor...) is in the shared suite (tests/test_algorithms.py).
"""

import numpy as np
import pytest
import torch as th

from sb3_coql.diffusion_ql import DiffusionQL
from sb3_coql.diffusion_ql.diffusion_ql import max_q_backup
from sb3_coql.edp import EDP
from tests.algorithm_cases import CallCounter, make_model

TD3BC = {"policy_improvement": "td3bc"}
IQL = {"policy_improvement": "iql"}
# EDP's own default chain (T = 1000, linear) is far too long for these tests.
SHORT_CHAIN = {"n_diffusion_steps": 5, "beta_schedule": "vp"}
EMA_VARIANTS = [
    pytest.param(DiffusionQL, {}, id="diffusion_ql"),
    pytest.param(EDP, {**TD3BC, **SHORT_CHAIN}, id="edp_td3bc"),
]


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
    """One actor call with gradients; the EMA actor's target actions take n_inference_steps calls, whatever T."""
    n_inference_steps = 5
    calls = {}
    for n_steps in (5, 20):
        settings = {**SHORT_CHAIN, "n_diffusion_steps": n_steps, "n_inference_steps": n_inference_steps, **variant}
        model = make_model(EDP, good_bad_env, good_bad_dataset, **settings)
        calls[n_steps] = denoiser_calls_per_update(model)
    expected_target_calls = n_inference_steps if variant == TD3BC else 0
    assert calls[5] == calls[20] == (1, expected_target_calls)


def test_edp_predicts_in_n_inference_steps_when_T_is_long(good_bad_env, good_bad_dataset):
    model = make_model(
        EDP, good_bad_env, good_bad_dataset, n_diffusion_steps=100, n_inference_steps=4, n_action_samples=3
    )
    actor = CallCounter(model.actor)
    actions, _ = model.predict(np.zeros((7, 2), np.float32), deterministic=True)
    assert actor.calls == 4 and actor.rows == 4 * 7 * 3
    assert actions.shape == (7, 2) and np.all(np.abs(actions) <= 1)


@pytest.mark.parametrize(("n_diffusion_steps", "chosen", "expected"), [(10, 4, 4), (10, None, 10), (20, None, 15)])
def test_edp_samples_at_most_15_steps_by_default(good_bad_env, good_bad_dataset, n_diffusion_steps, chosen, expected):
    """EDP's sampler takes min(T, n_inference_steps) steps, 15 unless told (EDP's DPM-Solver uses 15)."""
    settings = {"n_diffusion_steps": n_diffusion_steps, "beta_schedule": "vp"}
    settings |= {} if chosen is None else {"n_inference_steps": chosen}
    assert make_model(EDP, good_bad_env, good_bad_dataset, **settings).policy.n_inference_steps == expected


@pytest.mark.parametrize(("algo_class", "variant"), EMA_VARIANTS)
def test_the_ema_actor_keeps_its_weights_until_step_start_ema_then_lags_the_actor(
    good_bad_env, good_bad_dataset, algo_class, variant
):
    model = make_model(algo_class, good_bad_env, good_bad_dataset, step_start_ema=5, update_ema_every=1, **variant)
    initial = {name: tensor.clone() for name, tensor in model.actor_target.state_dict().items()}

    def ema_equals(weights: dict[str, th.Tensor]) -> bool:
        return all(th.equal(tensor, weights[name]) for name, tensor in model.actor_target.state_dict().items())

    model.learn(5)
    assert ema_equals(initial), "the EMA actor must not move before step_start_ema updates"
    assert not ema_equals(model.actor.state_dict())
    model.learn(5, reset_num_timesteps=False)
    assert not ema_equals(initial) and not ema_equals(model.actor.state_dict())


def test_max_q_backup_is_the_twin_min_of_each_critic_max():
    q1 = th.tensor([[1.0], [5.0], [2.0], [0.0]])
    q2 = th.tensor([[4.0], [3.0], [1.0], [1.5]])
    # Two next states with two sampled actions each: max per critic (5, 4) and (2, 1.5), then the twin min.
    th.testing.assert_close(max_q_backup((q1, q2), n_samples=2), th.tensor([[4.0], [1.5]]))


@pytest.mark.parametrize("algo_class", [DiffusionQL, EDP])
def test_max_q_backup_samples_ten_target_actions_per_next_state(good_bad_env, good_bad_dataset, algo_class):
    model = make_model(algo_class, good_bad_env, good_bad_dataset, max_q_backup=True, **SHORT_CHAIN)
    model._setup_learn(1)
    target = CallCounter(model.actor_target)
    model.train(gradient_steps=2, batch_size=16)
    assert target.rows == 2 * model.policy.n_diffusion_steps * 16 * 10
    logged = model.logger.name_to_value
    for key in ("train/critic_loss", "train/actor_loss", "train/bc_loss", "train/q_loss"):
        assert np.isfinite(logged[key]), key


def test_unknown_policy_improvement_is_refused(good_bad_env, good_bad_dataset):
    with pytest.raises(ValueError, match="td3bc"):
        make_model(EDP, good_bad_env, good_bad_dataset, policy_improvement="crr")
