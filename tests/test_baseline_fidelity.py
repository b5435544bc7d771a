"""
The baselines as their authors' code runs them (issue 14), one test per difference that was fixed: Diffusion-QL's
fixed critic rate and standardised pen rewards, raw observations, IQL's actor dropout on Adroit and Kitchen and its
update order, EDP's IQL loss, [-1, 1] rewards, update order and per-network gradient clipping, IDQL's EMA sampler,
LN-ResNet denoiser, batch, AdamW actor and LayerNorm V; filtered behaviour cloning's data; and the Table-1 protocol
(final and best evaluation, stochastic selection, bootstrap intervals, the medium budget).
"""

import json
import math
import warnings

import minari
import numpy as np
import pytest
import torch as th
from minari.data_collector.episode_buffer import EpisodeBuffer
from torch import nn

from sb3_coql import EDP, IDQL, IQL, CoQL, DiffusionBC, DiffusionQL
from sb3_coql.common.critics import EnsembleCritic, clip_grad_norm_per_critic_
from sb3_coql.common.diffusion import NoisePredictionNetwork
from sb3_coql.common.hyperparameters import load_hyperparameters
from sb3_coql.common.torch_layers import IDQL_LN_RESNET, ResidualBlock, build_denoiser
from sb3_coql.datasets import DatasetError, FilteredOfflineData, load_offline_data, top_episodes
from sb3_coql.edp.edp import edp_awr_loss, reconstruction_log_likelihood
from tests.algorithm_cases import OBSERVATIONS, CallCounter, assert_same_rollout, make_model
from tests.benchmark_modules import load_benchmark
from tests.good_bad import GOOD_BAD_ENV_ID, make_good_bad_dataset

SHORT_CHAIN = {"n_diffusion_steps": 5, "beta_schedule": "vp"}
# IDQL's LN-ResNet, narrower so that the tests stay fast; every other setting is IDQL's.
SMALL_LN_RESNET = {"net_arch": {**IDQL_LN_RESNET, "hidden_dim": 32}}
PEN, KITCHEN = "AdroitHandPen-v1", "FrankaKitchen-v1"


def flat_parameters(module: nn.Module) -> th.Tensor:
    return th.cat([parameter.detach().flatten() for parameter in module.parameters()])


def record_optimizer_steps(model, names: tuple[str, ...], record) -> list[tuple[str, object]]:
    """
    Calls ``record(name)`` just before each step of the optimizer of ``model.<name>``, its gradients in place;
    returns the (name, record's result) of every step, in the order they ran.
    """
    steps: list[tuple[str, object]] = []
    for name in names:
        getattr(model, name).optimizer.register_step_pre_hook(
            lambda _optimizer, _args, _kwargs, name=name: steps.append((name, record(name)))
        )
    return steps


# --- Diffusion-QL ---------------------------------------------------------------------------------------------


def test_diffusion_ql_keeps_its_critic_at_3e4_when_the_actor_takes_the_datasets_rate(
    tmp_path, good_bad_env, good_bad_dataset
):
    """agents/ql_diffusion.py:74 and :87: only the actor takes main.py's per-dataset lr (pen: 3e-5)."""
    model = make_model(DiffusionQL, good_bad_env, good_bad_dataset, learning_rate=3e-5)
    model.learn(3)
    assert model.actor.optimizer.param_groups[0]["lr"] == 3e-5
    assert model.critic.optimizer.param_groups[0]["lr"] == 3e-4
    model.save(tmp_path / "dql")
    loaded = DiffusionQL.load(tmp_path / "dql", env=good_bad_env, dataset=good_bad_dataset)
    loaded.learn(1, reset_num_timesteps=False)
    assert loaded.critic.optimizer.param_groups[0]["lr"] == 3e-4
    # The option of one rate for every network stays; EDP's code uses one rate for all (diffusion/dql.py:117-134).
    shared = make_model(DiffusionQL, good_bad_env, good_bad_dataset, learning_rate=3e-5, critic_learning_rate=None)
    edp = make_model(EDP, good_bad_env, good_bad_dataset, learning_rate=3e-5, **SHORT_CHAIN)
    for model in (shared, edp):
        model.learn(1)
        assert model.critic.optimizer.param_groups[0]["lr"] == 3e-5


@pytest.mark.parametrize(
    ("mode", "expected"),
    [
        ("standardize", lambda r: (r - r.mean()) / r.std(ddof=1)),  # Diffusion-QL, utils/data_sampler.py:25-26
        ("min_max", lambda r: 2 * (r - r.min()) / (r.max() - r.min()) - 1),  # EDP, diffusion/trainer.py:451-453
    ],
)
# Every algorithm that reads rewards has it from the base (DiffusionBC reads none).
@pytest.mark.parametrize("algo_class", [DiffusionQL, EDP, CoQL, IDQL, IQL])
def test_reward_normalization_transforms_every_training_reward(
    algo_class, mode, expected, good_bad_env, good_bad_dataset
):
    chain = {} if algo_class is IQL else SHORT_CHAIN
    model = make_model(
        algo_class,
        good_bad_env,
        good_bad_dataset,
        reward_normalization=mode,
        reward_scale=2.0,
        reward_bias=0.5,
        **chain,
    )
    rewards = good_bad_dataset["rewards"].astype(np.float64)
    stored = model.offline_buffer.rewards.squeeze(1).numpy()
    np.testing.assert_allclose(stored, 2.0 * expected(rewards) + 0.5, rtol=1e-5, atol=1e-5)
    # Online rewards (learn(online=True)) take the same transform as the dataset's.
    online = model._training_reward_scale * rewards + model._training_reward_bias
    np.testing.assert_allclose(online, stored, rtol=1e-5, atol=1e-5)


def test_reward_normalization_refuses_what_it_cannot_do(good_bad_env, good_bad_dataset):
    constant = {**good_bad_dataset, "rewards": np.ones_like(good_bad_dataset["rewards"])}
    with pytest.raises(DatasetError, match="reward_normalization='standardize' needs rewards that vary"):
        make_model(DiffusionQL, good_bad_env, constant, reward_normalization="standardize")
    with pytest.raises(ValueError, match="both rescale the rewards"):
        make_model(DiffusionQL, good_bad_env, good_bad_dataset, reward_normalization="min_max", normalize_returns=True)
    with pytest.raises(ValueError, match="Unknown reward_normalization"):
        make_model(DiffusionQL, good_bad_env, good_bad_dataset, reward_normalization="normalize")


def test_the_zoo_pen_entry_is_diffusion_qls(good_bad_env, good_bad_dataset):
    """main.py:33-34: actor lr 3e-5, eta 0.15 (cloned: 0.1), gn 7 (cloned: 8), reward_tune 'normalize'."""
    _, human = load_hyperparameters("diffusion_ql", PEN)
    _, cloned = load_hyperparameters("diffusion_ql", PEN, dataset="D4RL/pen/cloned-v2")
    assert human == {"learning_rate": 3e-5, "eta": 0.15, "reward_normalization": "standardize", "max_grad_norm": 7.0}
    assert cloned == {**human, "eta": 0.1, "max_grad_norm": 8.0}
    model = make_model(DiffusionQL, good_bad_env, good_bad_dataset, **human)
    model.learn(1)
    assert model.actor.optimizer.param_groups[0]["lr"] == 3e-5
    assert model.critic.optimizer.param_groups[0]["lr"] == 3e-4
    np.testing.assert_allclose(model.offline_buffer.rewards.std().item(), 1.0, rtol=1e-4)


# --- raw observations --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo_class", [DiffusionQL, EDP, IDQL, IQL])
def test_the_baselines_train_on_raw_observations_unless_asked(algo_class, good_bad_env, good_bad_dataset):
    """Every reference feeds d4rl.qlearning_dataset's observations as they are; normalising stays an option."""
    shifted = {
        **good_bad_dataset,
        "observations": good_bad_dataset["observations"] * 0.5 + 0.25,
        "next_observations": good_bad_dataset["next_observations"] * 0.5 + 0.25,
    }
    extra = SHORT_CHAIN if algo_class is EDP else {}
    raw = algo_class("MlpPolicy", good_bad_env, dataset=shifted, **extra)
    assert raw.normalize_observations is False
    assert th.equal(raw.policy.observation_mean, th.zeros(2)) and th.equal(raw.policy.observation_std, th.ones(2))
    normalized = algo_class("MlpPolicy", good_bad_env, dataset=shifted, normalize_observations=True, **extra)
    np.testing.assert_allclose(normalized.policy.observation_mean.numpy(), shifted["observations"].mean(0), rtol=1e-5)


# --- IQL ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", [PEN, KITCHEN])
def test_iql_puts_dropout_in_its_actor_on_adroit_and_kitchen(env_id, good_bad_env, good_bad_dataset):
    """configs/kitchen_config.py:16-17 (the README runs it for Kitchen and Adroit); mujoco_config.py: none."""
    _, settings = load_hyperparameters("iql", env_id)
    assert settings["policy_kwargs"] == {"dropout_rate": 0.1} and settings["temperature"] == 0.5
    assert "policy_kwargs" not in load_hyperparameters("iql", "Hopper-v5")[1]
    model = make_model(IQL, good_bad_env, good_bad_dataset, **settings)
    dropouts = [module for module in model.actor.modules() if isinstance(module, nn.Dropout)]
    assert [dropout.p for dropout in dropouts] == [0.1, 0.1]  # after each of the two hidden layers
    features = th.rand(64, 2)
    model.policy.set_training_mode(True)
    assert not th.equal(model.actor(features), model.actor(features))
    model.policy.set_training_mode(False)
    assert th.equal(model.actor(features), model.actor(features))


@pytest.mark.parametrize(
    ("algo_class", "settings", "order"),
    [
        (IQL, {}, ["value_net", "actor", "critic"]),  # learner.py:32-39
        (EDP, {"policy_improvement": "iql", **SHORT_CHAIN}, ["value_net", "actor", "critic"]),  # dql.py:601-646
        (EDP, {"policy_improvement": "td3bc", **SHORT_CHAIN}, ["actor", "critic"]),  # dql.py:336-371
    ],
    ids=["iql", "edp-iql", "edp-td3bc"],
)
def test_iql_and_edp_step_the_actor_on_the_critics_of_the_last_update(
    algo_class, settings, order, good_bad_env, good_bad_dataset
):
    """The actor's weights (IQL, EDP-IQL) read the target critic, and EDP-TD3's Q term the critic, not yet updated."""
    model = make_model(algo_class, good_bad_env, good_bad_dataset, **settings)
    critics = {"critic": model.critic, "critic_target": model.critic_target}
    before = {name: flat_parameters(critic) for name, critic in critics.items()}
    names = tuple(name for name in ("value_net", "actor", "critic") if name in order)
    steps = record_optimizer_steps(
        model, names, lambda _name: {name: th.equal(flat_parameters(c), before[name]) for name, c in critics.items()}
    )
    model.learn(1)
    assert [name for name, _ in steps] == order
    unchanged_at_actor_step = dict(steps)["actor"]
    assert unchanged_at_actor_step == {"critic": True, "critic_target": True}
    assert not th.equal(flat_parameters(model.critic_target), before["critic_target"])  # then Polyak-updated


# --- EDP ---------------------------------------------------------------------------------------------------------


def test_edps_iql_loss_is_the_denoising_loss_plus_awr_on_the_reconstructions_likelihood(good_bad_env, good_bad_dataset):
    """diffusion/dql.py:575-599: L_D - E[min(exp(beta (Q - V)), 100) log N(a; a^_0, I)], a^_0 clipped to the box."""
    model = make_model(EDP, good_bad_env, good_bad_dataset, policy_improvement="iql", **SHORT_CHAIN)
    model.learn(5)
    batch = model._sample_training_batch(64)
    state = model.train_generator.get_state()
    with th.no_grad():
        prediction = model.policy.noised_prediction(batch.features, batch.actions, model.train_generator)
        schedule, t = model.policy.schedule, prediction.t
        alpha_bar = schedule.alphas_cumprod[t].unsqueeze(1)
        reconstruction = (
            (prediction.noisy_actions - (1 - alpha_bar).sqrt() * prediction.predicted_noise) / alpha_bar.sqrt()
        ).clamp(-1, 1)
        log_likelihood = -0.5 * ((batch.actions - reconstruction) ** 2).sum(1, keepdim=True) - math.log(2 * math.pi)
        q = th.min(*model.critic_target(batch.features, batch.actions))
        weights = th.exp(model.temperature * (q - model.value_net(batch.features))).clamp(max=100)
        bc_loss = ((prediction.noise - prediction.predicted_noise) ** 2).mean()
        expected = bc_loss - (weights * log_likelihood).mean()
    model.train_generator.set_state(state)
    losses = model._train_awr_actor(batch)
    assert losses["actor_loss"] == pytest.approx(expected.item(), rel=1e-4)
    # The named pieces are those equations.
    th.testing.assert_close(reconstruction_log_likelihood(batch.actions, reconstruction), log_likelihood)
    th.testing.assert_close(edp_awr_loss(bc_loss, log_likelihood, weights), expected)


@pytest.mark.parametrize("env_id", [PEN, KITCHEN])
def test_edp_runs_its_iql_variant_on_rewards_mapped_onto_minus_one_one(env_id, good_bad_env, good_bad_dataset):
    """diffusion/trainer.py:438-453 (Kitchen and Adroit), with dql.py's IQL defaults (expectile 0.7, beta 3)."""
    _, settings = load_hyperparameters("edp", env_id)
    assert settings["policy_improvement"] == "iql" and settings["reward_normalization"] == "min_max"
    assert (settings["expectile"], settings["temperature"]) == (0.7, 3.0)
    model = make_model(EDP, good_bad_env, good_bad_dataset, **settings, **SHORT_CHAIN)
    rewards = model.offline_buffer.rewards
    assert rewards.min().item() == pytest.approx(-1.0) and rewards.max().item() == pytest.approx(1.0)


def test_per_critic_clipping_clips_each_twin_as_a_network_of_its_own():
    """EDP clips qf1 and qf2 with an optimizer each (diffusion/dql.py:125-134, :162-167): a norm per twin."""
    ensemble = EnsembleCritic(4, 2, [8], nn.ReLU, n_critics=2)
    separate: list[list[nn.Parameter]] = [[], []]
    for parameter in ensemble.parameters():
        # The second twin's gradient is 30 times the first's: only it is clipped at 0.5.
        parameter.grad = th.randn_like(parameter) * th.tensor([0.01, 0.3]).view(-1, *[1] * (parameter.dim() - 1))
        for i, twin in enumerate(separate):
            twin.append(nn.Parameter(th.zeros_like(parameter[i])))
            twin[-1].grad = parameter.grad[i].clone()
    norms = clip_grad_norm_per_critic_(ensemble, 0.5)
    expected = th.stack([th.nn.utils.clip_grad_norm_(twin, 0.5) for twin in separate])
    th.testing.assert_close(norms, expected)
    assert norms[0] < 0.5 < norms[1]
    for i, twin in enumerate(separate):
        for fused, alone in zip(ensemble.parameters(), twin, strict=True):
            th.testing.assert_close(fused.grad[i], alone.grad)


@pytest.mark.parametrize("policy_improvement", ["iql", "td3bc"])
def test_edp_clips_the_gradient_of_every_network_on_its_own(policy_improvement, good_bad_env, good_bad_dataset):
    """
    EDP's every optimizer is clip_by_global_norm(gn) then Adam (diffusion/dql.py:125-134): the policy, V and each of
    qf1 and qf2; Diffusion-QL's one clip over both twins (agents/ql_diffusion.py) would leave each below gn.
    """
    max_norm = 1e-3  # far below the gradients of a fresh network, so that every step is clipped
    model = make_model(
        EDP,
        good_bad_env,
        good_bad_dataset,
        policy_improvement=policy_improvement,
        max_grad_norm=max_norm,
        **SHORT_CHAIN,
    )

    def gradient_norms(name: str) -> th.Tensor:
        gradients = [parameter.grad for parameter in getattr(model, name).parameters() if parameter.grad is not None]
        if name == "critic":  # one norm per twin: the first dimension of every ensemble tensor
            return th.stack([g.flatten(start_dim=1).pow(2).sum(dim=1) for g in gradients]).sum(dim=0).sqrt()
        return th.stack([g.pow(2).sum() for g in gradients]).sum().sqrt().reshape(1)

    names = ("value_net", "actor", "critic") if policy_improvement == "iql" else ("actor", "critic")
    steps = record_optimizer_steps(model, names, gradient_norms)
    model.learn(3)
    assert sorted({name for name, _ in steps}) == sorted(names) and len(steps) == 3 * len(names)
    for name, norms in steps:
        th.testing.assert_close(norms, th.full_like(norms, max_norm), rtol=1e-3, atol=0, msg=name)
    # The option of no clipping stays; the gradients were far above max_norm.
    model = make_model(
        EDP, good_bad_env, good_bad_dataset, policy_improvement=policy_improvement, max_grad_norm=None, **SHORT_CHAIN
    )
    steps = record_optimizer_steps(model, names, gradient_norms)
    model.learn(1)
    assert all((norms > 10 * max_norm).all() for _, norms in steps)


# --- IDQL --------------------------------------------------------------------------------------------------------


def test_idql_samples_its_candidates_with_an_ema_of_its_actor(tmp_path, good_bad_env, good_bad_dataset):
    """ddpm_iql_simple/ddpm_iql_learner.py:266-268 (EMA after every actor step) and :282-283 (sampled with it)."""
    tau = 0.1
    model = make_model(IDQL, good_bad_env, good_bad_dataset, actor_ema_tau=tau)
    average = {name: parameter.detach().clone() for name, parameter in model.actor.named_parameters()}
    for _ in range(4):
        model.learn(1, reset_num_timesteps=False)
        for name, parameter in model.actor.named_parameters():
            average[name] = (1 - tau) * average[name] + tau * parameter.detach()
    for name, parameter in model.actor_target.named_parameters():
        th.testing.assert_close(parameter, average[name], rtol=1e-5, atol=1e-7)
    actor, target = CallCounter(model.actor), CallCounter(model.actor_target)
    model.predict(OBSERVATIONS, deterministic=False)
    assert actor.calls == 0 and target.calls == model.policy.n_inference_steps
    model.save(tmp_path / "idql")
    loaded = IDQL.load(tmp_path / "idql")
    assert_same_rollout(loaded, model)
    # Without the option IDQL has no EMA actor and samples with its actor, as before.
    assert not hasattr(make_model(IDQL, good_bad_env, good_bad_dataset).policy, "actor_target")


@pytest.mark.parametrize("env_id", ["Hopper-v5", PEN, KITCHEN])
def test_idqls_zoo_entries_are_its_d4rl_runs(env_id):
    """launcher/examples/train_ddpm_iql_offline.py:17-47: batch 512, 3M steps, LN-ResNet with dropout 0.1, EMA 0.001."""
    n_timesteps, settings = load_hyperparameters("idql", env_id)
    assert n_timesteps == settings["actor_lr_decay_steps"] == 3_000_000
    assert (settings["batch_size"], settings["actor_ema_tau"], settings["expectile"]) == (512, 0.001, 0.7)
    # :43-44, ddpm_iql_learner.py:117-119 (the actor's optax.adamw, weight decay 1e-4 by default).
    idql_networks = {"net_arch": IDQL_LN_RESNET, "value_layer_norm": True, "actor_weight_decay": 1e-4}
    assert settings["policy_kwargs"] == idql_networks
    assert settings.get("normalize_returns", False) == (env_id == "Hopper-v5")


def test_idqls_actor_trains_with_adamw_and_weight_decay_1e4_its_critics_with_adam(
    tmp_path, good_bad_env, good_bad_dataset
):
    """ddpm_iql_learner.py:117-119 (optax.adamw, default weight decay 1e-4), :130 and :145 (optax.adam)."""
    model = make_model(IDQL, good_bad_env, good_bad_dataset, learning_rate=1e-3)
    assert type(model.critic.optimizer) is th.optim.Adam and type(model.value_net.optimizer) is th.optim.Adam
    # Decoupled decay: with no gradient, one step multiplies every weight by 1 - lr * 1e-4 (Adam's moves nothing).
    weights = flat_parameters(model.actor)
    for parameter in model.actor.parameters():
        parameter.grad = th.zeros_like(parameter)
    model.actor.optimizer.step()
    th.testing.assert_close(flat_parameters(model.actor), weights * (1 - 1e-3 * 1e-4), rtol=1e-7, atol=0)
    assert not th.equal(flat_parameters(model.actor), weights)
    model.learn(2)
    model.save(tmp_path / "idql")
    loaded = IDQL.load(tmp_path / "idql", env=good_bad_env, dataset=good_bad_dataset)
    assert isinstance(loaded.actor.optimizer, th.optim.AdamW)
    assert loaded.actor.optimizer.param_groups[0]["weight_decay"] == 1e-4
    # 0 gives the actor the critics' optimizer; the navigation and bandit entries take it, as CoQL's Adam.
    plain = make_model(IDQL, good_bad_env, good_bad_dataset, policy_kwargs={"actor_weight_decay": 0.0})
    assert type(plain.actor.optimizer) is th.optim.Adam
    for env_id in ("sb3_coql/Navigation-v0", "sb3_coql/Bandit-v0"):
        assert load_hyperparameters("idql", env_id)[1]["policy_kwargs"] == {"actor_weight_decay": 0.0}
    with pytest.raises(ValueError, match="Fix: actor_weight_decay=0"):
        make_model(IDQL, good_bad_env, good_bad_dataset, policy_kwargs={"optimizer_class": th.optim.SGD})


def pendulum_dataset(n_transitions: int = 256) -> dict[str, np.ndarray]:
    """Random transitions in Pendulum-v1's spaces: 3-D observations, for a LayerNorm across them."""
    rng = np.random.default_rng(0)
    high = np.array([1.0, 1.0, 8.0], np.float32)
    return {
        "observations": rng.uniform(-high, high, (n_transitions, 3)).astype(np.float32),
        "actions": rng.uniform(-2, 2, (n_transitions, 1)).astype(np.float32),
        "rewards": rng.normal(size=n_transitions).astype(np.float32),
        "next_observations": rng.uniform(-high, high, (n_transitions, 3)).astype(np.float32),
        "terminals": np.zeros(n_transitions, bool),
        "timeouts": np.arange(n_transitions) % 64 == 63,
    }


def test_idqls_value_network_normalises_its_input_with_a_layer_norm(tmp_path, good_bad_env, good_bad_dataset):
    """ddpm_iql_learner.py:140-143, value_layer_norm=True (launcher :44): jaxrl5's MLP, LayerNorm first (mlp.py:34)."""
    model = make_model(IDQL, "Pendulum-v1", pendulum_dataset(), policy_kwargs={"value_layer_norm": True})
    layer_norm = model.value_net.net[0]
    assert isinstance(layer_norm, nn.LayerNorm) and layer_norm.eps == 1e-6  # flax's epsilon
    assert not any(isinstance(module, nn.LayerNorm) for module in model.critic.modules())  # Q has none (:126-128)
    # V's optimizer is over the V that is used, LayerNorm included.
    optimized = {id(parameter) for group in model.value_net.optimizer.param_groups for parameter in group["params"]}
    assert optimized == {id(parameter) for parameter in model.value_net.parameters()}
    # Each observation is normalised across its features: V cannot tell x from 2 x + 3.
    features = th.randn(16, 3)
    with th.no_grad():
        th.testing.assert_close(model.value_net(2 * features + 3), model.value_net(features), rtol=1e-4, atol=1e-5)
    model.learn(2)
    model.save(tmp_path / "idql")
    loaded = IDQL.load(tmp_path / "idql")
    assert isinstance(loaded.value_net.net[0], nn.LayerNorm)
    th.testing.assert_close(loaded.value_net(features), model.value_net(features))
    # Without it V sees the observation's scale; over 2 features a LayerNorm would keep only their order.
    plain = make_model(IDQL, "Pendulum-v1", pendulum_dataset())
    assert not any(isinstance(module, nn.LayerNorm) for module in plain.value_net.modules())
    with pytest.raises(ValueError, match=r"only their order.*Fix: value_layer_norm=False"):
        make_model(IDQL, good_bad_env, good_bad_dataset, policy_kwargs={"value_layer_norm": True})


def test_the_ln_resnet_has_idqls_layers():
    """jaxrl5/networks/resnet.py and diffusion.py: Dense(256), 3 x [dropout, LN, 4x-wide MLP] + skip, act, Dense."""
    action_dim, features_dim, width = 3, 11, 256
    time_embedding, body = build_denoiser(IDQL_LN_RESNET, action_dim, features_dim)
    fourier = 128 // 2
    encoder = (128 * 256 + 256) + (256 * 256 + 256)
    blocks = 3 * (2 * width + (width * 4 * width + 4 * width) + (4 * width * width + width))
    ends = ((action_dim + 256 + features_dim) * width + width) + (width * action_dim + action_dim)
    count = sum(parameter.numel() for parameter in [*time_embedding.parameters(), *body.parameters()])
    assert count == fourier + encoder + blocks + ends
    layer_norms = [module for module in body.modules() if isinstance(module, nn.LayerNorm)]
    assert len(layer_norms) == 3 and all(norm.eps == 1e-6 for norm in layer_norms)  # flax's epsilon
    network = NoisePredictionNetwork(action_dim, features_dim, IDQL_LN_RESNET)
    noisy, t, features = th.randn(8, action_dim), th.randint(1, 6, (8,)), th.randn(8, features_dim)
    network.train(True)
    assert not th.equal(network(noisy, t, features), network(noisy, t, features))  # dropout 0.1 in training
    network.train(False)
    assert th.equal(network(noisy, t, features), network(noisy, t, features))
    with pytest.raises(ValueError, match="'type' in \\['ln_resnet'\\]"):
        NoisePredictionNetwork(action_dim, features_dim, {"type": "unet"})
    with pytest.raises(ValueError, match="'depth'"):
        NoisePredictionNetwork(action_dim, features_dim, {"type": "ln_resnet", "depth": 3})


@pytest.mark.parametrize(
    ("algo_class", "settings"),
    [
        (DiffusionQL, {"step_start_ema": 1, "update_ema_every": 1}),
        (EDP, SHORT_CHAIN),
        (IDQL, {"actor_ema_tau": 0.01}),
        (DiffusionBC, {}),
        (CoQL, {}),
    ],
)
def test_any_diffusion_policy_takes_the_ln_resnet_through_policy_kwargs(
    algo_class, settings, tmp_path, good_bad_env, good_bad_dataset
):
    model = make_model(algo_class, good_bad_env, good_bad_dataset, policy_kwargs=SMALL_LN_RESNET, **settings)
    assert sum(isinstance(module, ResidualBlock) for module in model.actor.modules()) == 3
    if getattr(model.policy, "use_actor_target", False):
        assert model.actor_target.state_dict().keys() == model.actor.state_dict().keys()
    model.learn(3)
    model.save(tmp_path / "model")
    loaded = algo_class.load(tmp_path / "model")
    assert loaded.policy.net_arch == SMALL_LN_RESNET["net_arch"]
    assert_same_rollout(loaded, model)


# --- filtered behaviour cloning ------------------------------------------------------------------------------------


def scored_episodes(returns: list[float], length: int = 3) -> dict[str, np.ndarray]:
    """Episodes of ``length`` steps whose rewards sum to ``returns``, observations numbering the transitions."""
    n = len(returns) * length
    rewards = np.repeat(np.asarray(returns, np.float32) / length, length)
    ends = np.arange(n) % length == length - 1
    observations = np.stack([np.arange(n), -np.arange(n)], axis=1).astype(np.float32) / n
    return {
        "observations": observations,
        "actions": np.clip(observations[:, ::-1] * 2, -1, 1),
        "rewards": rewards,
        "next_observations": np.roll(observations, -1, axis=0),
        "terminals": ends,
        "timeouts": np.zeros(n, bool),
    }


def test_top_episodes_keeps_the_best_whole_episodes_unaltered():
    returns = [3.0, 9.0, 1.0, 9.0, 5.0, 7.0, 0.0, 2.0, 8.0, 4.0]
    source = load_offline_data(scored_episodes(returns))
    best = top_episodes(source, fraction=0.3)
    assert isinstance(best, FilteredOfflineData)
    # ceil(0.3 x 10) = 3 episodes: returns 9, 9 and 8, kept in their original order.
    np.testing.assert_array_equal(best.selection.kept_episodes, [1, 3, 8])
    np.testing.assert_allclose(best.episode_returns, [9.0, 9.0, 8.0], rtol=1e-6)
    rows = np.isin(source.episode_ids, [1, 3, 8])
    for name in ("observations", "actions", "rewards", "next_observations", "terminations", "truncations"):
        np.testing.assert_array_equal(getattr(best, name), getattr(source, name)[rows], err_msg=name)
    np.testing.assert_array_equal(best.episode_ids, np.repeat([0, 1, 2], 3))
    assert (best.selection.n_episodes, best.selection.min_kept_return) == (10, pytest.approx(8.0))
    assert best.selection.max_dropped_return == pytest.approx(7.0)
    assert "top 30%" in best.source and "3 of 10" in best.source
    # Ties at the cut keep the earlier episode; a fraction of 1 keeps everything.
    np.testing.assert_array_equal(top_episodes(source, 0.1).selection.kept_episodes, [1])
    assert top_episodes(source, 1.0).n_transitions == source.n_transitions


@pytest.mark.parametrize("fraction", [0, -0.1, 1.5, True, "10%"])
def test_top_episodes_refuses_a_fraction_outside_0_1(fraction):
    with pytest.raises(ValueError, match="fraction must be a number in \\(0, 1\\]"):
        top_episodes(scored_episodes([1.0, 2.0]), fraction)


@pytest.mark.parametrize("algo_class", [DiffusionBC, IQL])
def test_any_algorithm_trains_on_the_top_episodes(algo_class, good_bad_env, good_bad_minari):
    best = top_episodes(good_bad_minari, fraction=0.5)
    assert best.selection.source == good_bad_minari and best.n_episodes == math.ceil(best.selection.n_episodes / 2)
    model = make_model(algo_class, good_bad_env, best)
    model.learn(2)
    assert model.dataset_source == best.source
    np.testing.assert_array_equal(model.offline_buffer.observations.numpy(), best.observations)


# --- the Table-1 protocol (benchmarks/d4rl_table.py) ---------------------------------------------------------------

SCORED_ID = "test/good-bad-scored-v0"


@pytest.fixture(scope="module")
def runner():
    return load_benchmark("d4rl_table")


@pytest.fixture(scope="module")
def scored_minari(isolated_minari_storage) -> str:
    """The one-step good/bad task as a Minari dataset with reference returns (0 and 1), so runs are scored."""
    data = make_good_bad_dataset(400)
    episodes = [
        EpisodeBuffer(
            id=i,
            observations=np.stack([data["observations"][i], data["next_observations"][i]]),
            actions=data["actions"][i : i + 1],
            rewards=data["rewards"][i : i + 1],
            terminations=np.ones(1, bool),
            truncations=np.zeros(1, bool),
        )
        for i in range(len(data["rewards"]))
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            SCORED_ID, episodes, env=GOOD_BAD_ENV_ID, algorithm_name="test", ref_min_score=0.0, ref_max_score=1.0
        )
    return SCORED_ID


def test_the_table_selects_among_candidates_stochastically_and_has_filtered_bc_rows(runner):
    rows = {configuration.label: configuration for configuration in runner.CONFIGURATIONS}
    for label in ("CoQL", "CoQL, no consistent critic", "DiffusionQL", "EDP", "IDQL"):
        assert rows[label].deterministic is False, label
    assert rows["IDQL"].arguments["selection"] == "softmax"  # the paper's IDQL baseline (Section 5.2)
    assert rows["IQL"].deterministic is True  # its Gaussian's mean, as IQL's evaluation (temperature 0)
    assert [(c.algo, c.top_fraction) for c in runner.CONFIGURATIONS if c.top_fraction] == [
        ("diffusion_bc", 0.1),
        ("diffusion_bc", 0.5),
    ]
    assert len({configuration.slug for configuration in runner.CONFIGURATIONS}) == len(runner.CONFIGURATIONS)


def test_the_medium_budget_lies_between_quick_and_full(runner):
    assert runner.QUICK.gradient_steps < runner.MEDIUM.gradient_steps < 1_000_000
    assert runner.FULL.gradient_steps is None
    assert runner.MEDIUM.gradient_steps % runner.MEDIUM.eval_every == 0
    # Shorter budgets start the EMA actors within the budget and spread the actors' lr decay over it.
    overrides = runner.short_budget_overrides
    medium = runner.MEDIUM.gradient_steps
    assert overrides("diffusion_ql", medium)["step_start_ema"] == medium // 10
    assert overrides("iql", 5000) == {"actor_lr_decay_steps": 5000}
    assert overrides("idql", 1000)["actor_ema_tau"] is None and "actor_ema_tau" not in overrides("idql", 5000)
    assert overrides("coql", 5000) == {"n_diffusion_steps": 5}
    # EDP's linear betas would not reach noise in 5 steps: its short chain takes the VP schedule. The rule follows
    # the configuration's schedule, not the algorithm's name.
    assert overrides("edp", 5000)["beta_schedule"] == "vp"
    assert "beta_schedule" not in overrides("edp", 5000, {"beta_schedule": "cosine"})
    assert overrides("coql", 5000, {"beta_schedule": "linear"})["beta_schedule"] == "vp"


def test_a_run_records_the_final_and_the_best_evaluation(runner, scored_minari, tmp_path):
    small = {"batch_size": 32, "policy_kwargs": {"net_arch": [16], "critic_net_arch": [16]}}
    iql = runner.Configuration("IQL", "iql", small, deterministic=True)
    result = runner.run_one(scored_minari, iql, 0, tmp_path, steps=30, n_eval_episodes=4, eval_every=10)
    curve = result["evaluations"]
    assert [evaluation["step"] for evaluation in curve] == [10, 20, 30]
    assert result["final_normalized_score"] == result["mean_normalized_score"] == curve[-1]["mean_normalized_score"]
    best = max(curve, key=lambda evaluation: evaluation["mean_normalized_score"])
    assert (result["best_normalized_score"], result["best_step"]) == (best["mean_normalized_score"], best["step"])
    assert result["selection"] == "deterministic" and result["eval_every"] == 10
    # A finished run is read back only for the budget it ran: budgets never mix in one table.
    assert runner.run_one(scored_minari, iql, 0, tmp_path, steps=30, n_eval_episodes=4, eval_every=10) == result
    with pytest.raises(ValueError, match="its own --output-dir"):
        runner.run_one(scored_minari, iql, 0, tmp_path, budget=runner.MEDIUM)


def test_a_killed_filtered_bc_run_resumes_with_its_evaluations(runner, scored_minari, tmp_path, monkeypatch):
    """The curve so far is saved with each checkpoint; stochastic evaluations repeat exactly after the resume."""
    small = {"batch_size": 32, "policy_kwargs": {"net_arch": [16]}}
    bc = runner.Configuration("Filtered BC, top 10%", "diffusion_bc", small, top_fraction=0.1)
    run = {"steps": 40, "n_eval_episodes": 3, "eval_every": 10, "checkpoint_every": 20}
    uninterrupted = runner.run_one(scored_minari, bc, 0, tmp_path / "uninterrupted", **run)

    class KilledAtStep30(runner.TrainingCheckpoint):
        def _on_step(self) -> bool:
            super()._on_step()
            if self.num_timesteps == 30:
                raise KeyboardInterrupt("killed")
            return True

    monkeypatch.setattr(runner, "TrainingCheckpoint", KilledAtStep30)
    with pytest.raises(KeyboardInterrupt):
        runner.run_one(scored_minari, bc, 0, tmp_path / "killed", **run)
    monkeypatch.undo()
    progress = json.loads((tmp_path / "killed" / runner.run_name(scored_minari, bc, 0) / "progress.json").read_text())
    assert progress["num_timesteps"] == 20 and [e["step"] for e in progress["evaluations"]] == [10, 20]
    resumed = runner.run_one(scored_minari, bc, 0, tmp_path / "killed", **run)
    assert resumed["resumed_from_step"] == 20
    assert resumed["evaluations"] == uninterrupted["evaluations"]
    assert "top 10%" in resumed["training_data"] and resumed["selection"] == "stochastic"


def test_cells_are_means_over_seeds_with_bootstrap_intervals(runner):
    assert runner.bootstrap_interval([50.0]) is None
    low, high = runner.bootstrap_interval([40.0, 50.0, 60.0])
    assert 40.0 <= low < 50.0 < high <= 60.0
    assert runner.bootstrap_interval([40.0, 50.0, 60.0]) == (low, high)  # a fixed generator: the table repeats
    narrow = runner.bootstrap_interval([49.0, 50.0, 51.0])
    assert narrow[1] - narrow[0] < high - low
    results = [
        {
            "dataset": "d",
            "label": "IQL",
            "seed": seed,
            "mean_normalized_score": final,
            "best_normalized_score": best,
            "gradient_steps": 10,
            "eval_every": 5,
            "train_seconds": 1.0,
            "eval_seconds": 1.0,
        }
        for seed, final, best in ((0, 40.0, 45.0), (1, 60.0, 70.0))
    ]
    report = runner.summarize(results, ["d"], (runner.Configuration("IQL", "iql"),))
    cell = report["rows"][0]["cells"]["IQL"]
    assert (cell["mean"], cell["best_mean"]) == (50.0, 57.5)
    assert cell["ci"] == runner.bootstrap_interval([40.0, 60.0])
    table = runner.markdown_table(report)
    assert "| d | IQL | 50.0 [40.0, 60.0] | 57.5 [45.0, 70.0] | 2 | 5 |" in table


def test_the_table_states_which_observations_each_configuration_trained_on(runner):
    """CoQL keeps normalised observations where the baselines take raw ones: Table 1 must say so."""
    results = [
        {"label": "CoQL", "algo": "coql", "hyperparameters": {}},
        {"label": "IQL", "algo": "iql", "hyperparameters": {}},
        {"label": "IQL, normalised", "algo": "iql", "hyperparameters": {"normalize_observations": True}},
    ]
    assert runner.observation_handling(results) == {"CoQL": "normalised", "IQL": "raw", "IQL, normalised": "normalised"}
    assert runner.observation_handling([{"label": "IQL"}]) == {"IQL": "not recorded"}
