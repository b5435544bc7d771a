"""The baselines: IDQL and IQL improve on half-bad data where DiffusionBC only clones it, IDQL's expectile
selection samples only what its weights allow, and the SB3 API (save/load, batched predict, schedules)."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_coql.diffusion_bc import DiffusionBC
from sb3_coql.common.losses import expectile_weight
from sb3_coql.common.selection import select_by_energy
from sb3_coql.idql import IDQL
from sb3_coql.iql import IQL
from tests.good_bad import GOOD_RADIUS, SMALL_NETWORKS, GoodBadEnv, fraction_good, good_action, make_good_bad_dataset

ALGORITHMS = [IDQL, IQL, DiffusionBC]
SELECTIONS = ["expectile", "softmax", "argmax"]
# IDQL's arg-max trusts Q only among actions near the data, and a ReLU critic extrapolates above 1 past the
# good action: the behaviour model must be sharp first. With SMALL_NETWORKS at 1e-3 it is not after 1500
# steps (IDQL then scores 0.1-0.8 over four seeds); at 3e-3 with a constant rate (the cosine decay is meant
# for runs of millions of steps) 1000 steps give >= 0.99 on each, so the improvement test uses 3e-3 for all.
IMPROVEMENT_LEARNING_RATE = 3e-3
IMPROVEMENT_STEPS = {DiffusionBC: 1500, IDQL: 1000, IQL: 500}
N_EVAL_OBSERVATIONS = 1000  # stochastic choices are compared on many observations, so noise does not decide


def make_model(cls, env, dataset, **kwargs):
    kwargs.setdefault("policy_kwargs", SMALL_NETWORKS)
    kwargs.setdefault("batch_size", 128)
    kwargs.setdefault("learning_rate", 1e-3)
    return cls("MlpPolicy", env, dataset=dataset, seed=0, **kwargs)


def trained(cls):
    model = make_model(
        cls, GoodBadEnv(), make_good_bad_dataset(), learning_rate=IMPROVEMENT_LEARNING_RATE, actor_lr_decay=False
    )
    return model.learn(IMPROVEMENT_STEPS[cls])


def stochastic_fraction_good(actions_of, seed: int = 7) -> float:
    observations = np.random.default_rng(seed).uniform(-1, 1, (N_EVAL_OBSERVATIONS, 2)).astype(np.float32)
    actions = actions_of(observations)
    return float(np.mean(np.linalg.norm(actions - good_action(observations), axis=1) < GOOD_RADIUS))


def behaviour_samples(model: IDQL):
    """One unselected action per observation from IDQL's diffusion model: what IDQL would do without its critic."""

    def actions_of(observations: np.ndarray) -> np.ndarray:
        with th.no_grad():
            features = model.policy.observation_features(th.as_tensor(observations))
            return model.policy.sample_actions(features, model.policy._generator()).numpy()

    return actions_of


def test_idql_and_iql_improve_on_half_bad_data_where_diffusion_bc_clones(good_bad_dataset):
    """
    One test, so that parallel workers do not each train the three models. Training does not depend on
    IDQL's selection: one IDQL model is trained and its selection switched.
    """
    bc_model, idql_model, iql_model = trained(DiffusionBC), trained(IDQL), trained(IQL)

    # DiffusionBC reads no reward: good and bad actions come out about as often as in the data.
    observations = np.random.default_rng(7).uniform(-1, 1, (N_EVAL_OBSERVATIONS, 2)).astype(np.float32)
    actions, _ = bc_model.predict(observations)
    near_good = np.mean(np.linalg.norm(actions - good_action(observations), axis=1) < GOOD_RADIUS)
    near_bad = np.mean(np.linalg.norm(actions + good_action(observations), axis=1) < GOOD_RADIUS)
    cloned = fraction_good(bc_model)
    assert cloned <= good_bad_dataset["rewards"].mean() + 0.1
    assert abs(near_good - near_bad) < 0.15 and near_bad > 0.2, (near_good, near_bad)

    assert fraction_good(iql_model) >= max(0.8, cloned + 0.3)
    for selection in SELECTIONS:
        idql_model.policy.selection = selection
        assert fraction_good(idql_model) >= max(0.8, cloned + 0.3), selection
        chosen = stochastic_fraction_good(lambda obs: idql_model.predict(obs, deterministic=False)[0])
        if selection == "argmax":
            assert chosen >= 0.8
        else:
            # Sampling by weights keeps bad candidates possible (weight 1 - tau, or exp(Q) with Q ~ 0), but
            # the choice must still be better than the candidates it is made from.
            assert chosen > stochastic_fraction_good(behaviour_samples(idql_model)) + 0.05, selection


def test_diffusion_bc_has_no_critic(good_bad_env, good_bad_dataset):
    model = make_model(DiffusionBC, good_bad_env, good_bad_dataset)
    assert not hasattr(model.policy, "critic") and not hasattr(model.policy, "value_net")
    assert model._optimizer_names() == ["actor.optimizer"]


@pytest.mark.parametrize(
    ("cls", "kwargs"),
    [(IDQL, {"selection": selection}) for selection in SELECTIONS] + [(IQL, {}), (DiffusionBC, {})],
)
def test_save_load_predicts_exactly_the_same(tmp_path, good_bad_env, good_bad_dataset, cls, kwargs):
    model = make_model(cls, good_bad_env, good_bad_dataset, **kwargs)
    model.learn(30)
    model.save(tmp_path / "model")
    observations = np.random.default_rng(0).uniform(-1, 1, (7, 2)).astype(np.float32)
    loaded = cls.load(tmp_path / "model")  # no env, no dataset
    for deterministic in (True, False):
        expected, _ = model.predict(observations, deterministic=deterministic)
        actual, _ = loaded.predict(observations, deterministic=deterministic)
        np.testing.assert_array_equal(actual, expected)
    for name, tensor in model.policy.state_dict().items():
        th.testing.assert_close(loaded.policy.state_dict()[name], tensor, msg=name)
    assert loaded.policy_kwargs == model.policy_kwargs


@pytest.mark.parametrize("cls", ALGORITHMS)
def test_batched_predict_with_a_vec_env(good_bad_dataset, cls):
    vec_env = make_vec_env(GoodBadEnv, n_envs=3)
    model = make_model(cls, vec_env, good_bad_dataset)
    for deterministic in (True, False):
        actions, _ = model.predict(vec_env.reset(), deterministic=deterministic)
        assert actions.shape == (3, 2) and np.all(np.abs(actions) <= 1)


def test_expectile_weights_are_tau_above_v_and_one_minus_tau_below():
    q_value = th.tensor([[1.0, 0.2, 0.5, -3.0]])
    weights = expectile_weight(q_value - th.tensor([[0.5]]), 0.7)
    th.testing.assert_close(weights, th.tensor([[0.7, 0.3, 0.7, 0.3]]))


def test_expectile_selection_samples_only_what_the_weights_allow():
    """tau = 1 gives weight 0 to every candidate below V: only the two above it may ever be chosen."""
    n_draws = 4000
    candidates = th.arange(5.0).reshape(1, 5, 1).expand(n_draws, 5, 1)
    q_value = th.tensor([0.1, 0.9, 0.2, 0.8, 0.3]).expand(n_draws, 5)
    generator = th.Generator().manual_seed(0)
    weights = expectile_weight(q_value - th.full((n_draws, 1), 0.5), 1.0)
    chosen = select_by_energy(candidates, q_value, 0.0, False, generator, weights=weights).squeeze(1)
    assert set(chosen.tolist()) == {1.0, 3.0}
    # With tau = 0.7 every candidate is possible, in proportion to its weight: 0.7 / 2.3 for those above V.
    weights = expectile_weight(q_value - th.full((n_draws, 1), 0.5), 0.7)
    chosen = select_by_energy(candidates, q_value, 0.0, False, generator, weights=weights).squeeze(1)
    frequencies = th.bincount(chosen.long(), minlength=5).float() / n_draws
    th.testing.assert_close(frequencies, weights[0] / weights[0].sum(), atol=0.03, rtol=0)


def test_selection_falls_back_to_argmax_when_no_weight_is_left():
    candidates = th.arange(3.0).reshape(1, 3, 1)
    q_value = th.tensor([[0.1, 0.4, 0.2]])
    chosen = select_by_energy(candidates, q_value, 0.0, False, th.Generator().manual_seed(0), weights=th.zeros(1, 3))
    assert chosen.item() == 1.0


def test_idql_policy_selects_with_its_critic(good_bad_env, good_bad_dataset, monkeypatch):
    """IDQLPolicy.select_action with hand-made Q and V: deterministic is the arg-max, expectile obeys V."""
    model = make_model(IDQL, good_bad_env, good_bad_dataset, expectile=1.0)
    policy = model.policy
    n_draws = 500
    q_table = th.tensor([0.1, 0.9, 0.2, 0.8, 0.3])
    monkeypatch.setattr(policy, "q_value", lambda features, actions: q_table.repeat(len(features) // 5).unsqueeze(1))
    monkeypatch.setattr(policy.value_net, "forward", lambda features: th.full((len(features), 1), 0.5))
    features = th.zeros(n_draws, 2)
    candidates = th.arange(5.0).reshape(1, 5, 1).expand(n_draws, 5, 1)
    generator = th.Generator().manual_seed(0)
    for selection in SELECTIONS:
        policy.selection = selection
        assert set(policy.select_action(features, candidates, True, generator).squeeze(1).tolist()) == {1.0}
    policy.selection = "expectile"
    assert set(policy.select_action(features, candidates, False, generator).squeeze(1).tolist()) == {1.0, 3.0}
    policy.selection = "argmax"
    assert set(policy.select_action(features, candidates, False, generator).squeeze(1).tolist()) == {1.0}


def test_unknown_selection_is_refused(good_bad_env, good_bad_dataset):
    with pytest.raises(ValueError, match="expectile"):
        make_model(IDQL, good_bad_env, good_bad_dataset, selection="max")


@pytest.mark.parametrize("cls", ALGORITHMS)
def test_actor_learning_rate_decays_and_losses_are_logged(tmp_path, good_bad_env, good_bad_dataset, cls):
    """The cosine decay reaches the actor only: the critics keep learning_rate."""
    # A horizon of 20 gradient steps: the last of the 20 steps runs at 0.6% of learning_rate.
    model = make_model(cls, good_bad_env, good_bad_dataset, actor_lr_decay_steps=20)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(20, log_interval=10)
    actor_learning_rate = model.actor.optimizer.param_groups[0]["lr"]
    assert 0 < actor_learning_rate < 0.01 * model.learning_rate
    if model.policy.use_critic:
        assert model.critic.optimizer.param_groups[0]["lr"] == model.learning_rate
        assert model.value_net.optimizer.param_groups[0]["lr"] == model.learning_rate
    header = (tmp_path / "progress.csv").read_text().splitlines()[0]
    expected = ["train/actor_loss", "train/actor_learning_rate"]
    if model.policy.use_critic:
        expected += ["train/critic_loss", "train/value_loss"]
    for key in expected:
        assert key in header
