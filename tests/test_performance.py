"""The speed-ups of the performance work change no result: the fused twin critic is two independent MLPs, the
sampling loop is the chain of reverse steps, DDIM takes n_inference_steps strided steps, and the multi-tensor
Adam is Adam. That every diffusion policy's ``predict`` is one batched pass, in n_inference_steps denoiser calls
saved with the model, is checked for each algorithm in the shared suite (tests/test_algorithms.py)."""

import pytest
import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from sb3_coql import CoQL
from sb3_coql.common.critics import EnsembleCritic, twin_q_min
from sb3_coql.common.diffusion import DiffusionSchedule, NoisePredictionNetwork, ddim_timesteps
from tests.algorithm_cases import CallCounter, make_model


def separate_critics(ensemble: EnsembleCritic, activation_fn: type[nn.Module]) -> list[nn.Sequential]:
    """SB3-style MLPs (as ``ContinuousCritic`` builds them) holding each ensemble member's weights."""
    linears = [layer for layer in ensemble.q_networks if hasattr(layer, "weight")]
    networks = []
    for member in range(ensemble.n_critics):
        sizes = [layer.out_features for layer in linears]
        network = nn.Sequential(*create_mlp(linears[0].in_features, 1, sizes[:-1], activation_fn))
        with th.no_grad():
            for linear, ensemble_layer in zip([m for m in network if isinstance(m, nn.Linear)], linears, strict=True):
                linear.weight.copy_(ensemble_layer.weight[member].T)
                linear.bias.copy_(ensemble_layer.bias[member, 0])
        networks.append(network)
    return networks


@pytest.mark.parametrize("activation_fn", [nn.ReLU, nn.Mish])
def test_fused_twin_critic_equals_separate_mlps(activation_fn):
    """Same Q values and the same gradients as n independent MLPs with the same weights."""
    th.manual_seed(0)
    ensemble = EnsembleCritic(5, 3, [32, 32], activation_fn, n_critics=3)
    networks = separate_critics(ensemble, activation_fn)
    features, actions = th.randn(64, 5), th.randn(64, 3)
    fused = ensemble(features, actions)
    separate = [network(th.cat([features, actions], dim=1)) for network in networks]
    assert len(fused) == 3
    for q_fused, q_separate in zip(fused, separate, strict=True):
        th.testing.assert_close(q_fused, q_separate)
    twin_min = th.min(th.cat(separate, dim=1), dim=1, keepdim=True).values
    th.testing.assert_close(twin_q_min(ensemble, features, actions), twin_min)

    sum(q.pow(2).mean() for q in fused).backward()
    sum(q.pow(2).mean() for q in separate).backward()
    first_fused, first_separate = ensemble.q_networks[0], networks[1][0]
    th.testing.assert_close(first_fused.weight.grad[1].T, first_separate.weight.grad)
    th.testing.assert_close(first_fused.bias.grad[1, 0], first_separate.bias.grad)


def test_fused_critics_are_independent():
    """Changing one member's weights changes that member's Q only."""
    ensemble = EnsembleCritic(4, 2, [16], nn.ReLU, n_critics=2)
    features, actions = th.randn(8, 4), th.randn(8, 2)
    before = ensemble(features, actions)
    with th.no_grad():
        ensemble.q_networks[-1].bias[1] += 1.0
    after = ensemble(features, actions)
    th.testing.assert_close(after[0], before[0])
    th.testing.assert_close(after[1], before[1] + 1.0)


def test_ensemble_critic_rejects_no_critics():
    with pytest.raises(ValueError, match="n_critics must be at least 1"):
        EnsembleCritic(4, 2, [16], nn.ReLU, n_critics=0)


# DDPM's linear betas reach noise only with a long chain (DiffusionSchedule refuses a short one).
@pytest.mark.parametrize("beta_schedule, n_steps", [("vp", 7), ("linear", 100), ("cosine", 7)])
def test_sampling_loop_equals_the_reverse_step_chain(beta_schedule, n_steps):
    """``sample`` is the chain of ``reverse_step`` calls from x_T, drawing its noise in the same order."""
    schedule = DiffusionSchedule(n_steps, beta_schedule)
    denoiser = NoisePredictionNetwork(2, 3, [16, 16]).eval()
    features = th.randn(10, 3)
    sampled = schedule.sample(denoiser, features, 2, th.Generator().manual_seed(1))

    generator = th.Generator().manual_seed(1)
    action = th.randn(10, 2, generator=generator)
    for step in range(n_steps, 0, -1):
        t = th.full((10,), step, dtype=th.long)
        noise = th.randn(action.shape, generator=generator)
        action = schedule.reverse_step(action, t, denoiser(action, t, features), noise)
    th.testing.assert_close(sampled, action, rtol=0, atol=1e-6)


def test_ddim_takes_n_inference_steps_evenly_strided_calls():
    schedule = DiffusionSchedule(20)
    denoiser = NoisePredictionNetwork(2, 3, [16])
    counter = CallCounter(denoiser)
    seen_steps: list[int] = []
    denoiser.register_forward_hook(lambda _m, inputs, _o: seen_steps.append(int(inputs[1][0])))
    actions = schedule.sample(denoiser, th.zeros(6, 3), 2, n_inference_steps=4)
    assert counter.calls == 4 and seen_steps == ddim_timesteps(20, 4) == [20, 14, 7, 1]
    assert actions.shape == (6, 2) and th.all(actions.abs() <= 1)
    schedule.sample(denoiser, th.zeros(6, 3), 2, n_inference_steps=20)  # T steps: the DDPM chain
    assert counter.calls == 4 + 20


@pytest.mark.parametrize("n_inference_steps", [0, 21])
def test_invalid_inference_steps_are_named(n_inference_steps):
    with pytest.raises(ValueError, match="n_inference_steps must be between 1 and n_diffusion_steps=20"):
        DiffusionSchedule(20).sample(
            NoisePredictionNetwork(2, 3, [8]), th.zeros(1, 3), 2, n_inference_steps=n_inference_steps
        )


def test_multi_tensor_adam_is_the_same_update_as_adam():
    """The policy's optimizers default to Adam's foreach implementation; the parameters follow the same path."""
    th.manual_seed(0)
    networks = [nn.Sequential(nn.Linear(4, 16), nn.ReLU(), nn.Linear(16, 1)) for _ in range(2)]
    networks[1].load_state_dict(networks[0].state_dict())
    optimizers = [
        th.optim.Adam(networks[0].parameters(), lr=1e-2),
        th.optim.Adam(networks[1].parameters(), lr=1e-2, foreach=True),
    ]
    for _ in range(20):
        inputs = th.randn(32, 4)
        for network, optimizer in zip(networks, optimizers, strict=True):
            optimizer.zero_grad()
            network(inputs).pow(2).mean().backward()
            optimizer.step()
    for ours, reference in zip(networks[1].parameters(), networks[0].parameters(), strict=True):
        th.testing.assert_close(ours, reference)


def test_policy_optimizers_use_the_multi_tensor_implementation(good_bad_env, good_bad_dataset):
    model = make_model(CoQL, good_bad_env, good_bad_dataset)
    assert model.actor.optimizer.defaults["foreach"] is True and model.critic.optimizer.defaults["foreach"] is True
    chosen = make_model(CoQL, good_bad_env, good_bad_dataset, policy_kwargs={"optimizer_kwargs": {"foreach": False}})
    assert chosen.actor.optimizer.defaults["foreach"] is False
