"""What is CoQL's own: the consistent critic's boundary condition Q~(s, a, 0) = Q(s, a) (c_skip(0) = 1), and one
update's cost independent of T. What every algorithm owes (learning, save/load, callbacks...) is in the shared
suite (tests/test_algorithms.py), which runs CoQL with and without the consistent critic, and in chunks."""

import numpy as np
import pytest
import torch as th

from sb3_coql import CoQL
from tests.algorithm_cases import CallCounter, make_model
from tests.good_bad import GOOD_RADIUS, good_action


def test_consistent_critic_is_q_at_step_zero(good_bad_env, good_bad_dataset):
    model = make_model(CoQL, good_bad_env, good_bad_dataset)
    model.learn(50)
    features = model.policy.observation_features(th.rand(32, 2) * 2 - 1)
    actions = th.rand(32, 2) * 2 - 1
    with th.no_grad():
        q_tilde = model.policy.consistent_q_value(features, actions, th.zeros(32, dtype=th.long))
        q_value = model.policy.q_value(features, actions)
        q_tilde_noisy = model.policy.consistent_q_value(features, actions, th.full((32,), 3))
    th.testing.assert_close(q_tilde, q_value)
    assert not th.allclose(q_tilde_noisy, q_value), "at t > 0 the learned residual F must contribute"


def test_the_value_prior_starts_q_tilde_at_v_where_the_noise_hides_the_action(
    good_bad_env, good_bad_dataset, tmp_path
):
    """With F silent, "value" gives Q at t = 0 and c_skip Q + (1 - c_skip) V above: at the noisiest step Q~ - V is
    a small share of Q - V, so the untrained F cannot clip the advantage weights as "zero" (Q~ ~ 0) does."""
    model = make_model(CoQL, good_bad_env, good_bad_dataset, policy_kwargs={"consistent_critic_prior": "value"})
    model.learn(20)
    policy = model.policy
    last_layer = [module for module in policy.consistent_critic.residual if isinstance(module, th.nn.Linear)][-1]
    with th.no_grad():
        last_layer.weight.zero_()
        last_layer.bias.zero_()
        # V far from 0, as returns of -1 per step make it.
        value_bias = [m for m in policy.value_net.modules() if isinstance(m, th.nn.Linear)][-1].bias
        value_bias.sub_(50.0)
    features = policy.observation_features(th.rand(32, 2) * 2 - 1)
    actions = th.rand(32, 2) * 2 - 1
    top = policy.schedule.n_diffusion_steps
    with th.no_grad():
        q_value, value = policy.q_value(features, actions), policy.value_net(features)
        th.testing.assert_close(policy.consistent_q_value(features, actions, th.zeros(32, dtype=th.long)), q_value)
        c_skip, _ = policy.consistent_critic.boundary_coefficients(policy.schedule.noise_levels[top])
        noisy = policy.consistent_q_value(features, actions, th.full((32,), top))
        th.testing.assert_close(noisy, c_skip * q_value + (1 - c_skip) * value)
        assert (noisy - value).abs().max() < 10.0 <= (0 - value).abs().min()
    model.save(tmp_path / "coql")
    reloaded = CoQL.load(tmp_path / "coql")
    assert reloaded.policy.consistent_critic_prior == "value"
    with pytest.raises(ValueError, match="Unknown consistent_critic_prior 'mean'"):
        make_model(CoQL, good_bad_env, good_bad_dataset, policy_kwargs={"consistent_critic_prior": "mean"})


@pytest.mark.parametrize("use_consistent_critic", [True, False])
def test_one_update_evaluates_the_denoiser_once_for_any_T(good_bad_env, good_bad_dataset, use_consistent_critic):
    calls = {}
    for n_steps in (5, 100):
        model = make_model(
            CoQL, good_bad_env, good_bad_dataset, n_diffusion_steps=n_steps, use_consistent_critic=use_consistent_critic
        )
        model._setup_learn(1)
        actor = CallCounter(model.actor)
        model.train(gradient_steps=3, batch_size=64)
        calls[n_steps] = actor.calls
    assert calls[5] == calls[100] == 3


def test_forward_weights_score_the_data_action_so_the_policy_itself_improves(good_bad_env, good_bad_dataset):
    """weighted_action="forward" scores the data's action noised to t - 1: at t = 1 the weight is IQL's
    exp(alpha (Q(s, a_0) - V(s))), and the weighted regression's minimiser moves towards the good actions. The
    paper's reverse step scores a function of a_t alone, which leaves the minimiser at cloning's: half the data is
    good, so the raw policy (one sample, no selection among candidates) stays near a coin flip."""
    from sb3_coql.common.losses import advantage_weights

    raw_success = {}
    for weighted_action in ("reverse_step", "forward"):
        model = make_model(CoQL, good_bad_env, good_bad_dataset, weighted_action=weighted_action, temperature=10.0)
        model.learn(1500)
        policy = model.policy
        observations = th.rand(256, 2) * 2 - 1
        features = policy.observation_features(observations)
        actions = th.rand(256, 2) * 2 - 1
        with th.no_grad():
            _, training_noise, noisy, predicted = policy.noised_prediction(features, actions)
            ones = th.ones(256, dtype=th.long)
            weights = model.denoising_weights(features, ones, noisy, predicted, th.zeros_like(noisy), actions,
                                              training_noise)
            iql = advantage_weights(policy.q_value(features, actions), model.value_net(features),
                                    model.temperature, model.max_weight)
        if weighted_action == "forward":
            th.testing.assert_close(weights, iql)
        else:
            assert not th.allclose(weights, iql)
        policy.n_action_samples = 1
        env_observations = np.random.default_rng(1).uniform(-1, 1, (300, 2)).astype(np.float32)
        chosen, _ = model.predict(env_observations, deterministic=False)
        raw_success[weighted_action] = float(np.mean(
            np.linalg.norm(chosen - good_action(env_observations), axis=1) < GOOD_RADIUS
        ))
    assert raw_success["reverse_step"] < 0.7 < raw_success["forward"], raw_success
    with pytest.raises(ValueError, match="Unknown weighted_action 'posterior'"):
        make_model(CoQL, good_bad_env, good_bad_dataset, weighted_action="posterior")
