"""
What is IDQL's and DiffusionBC's own. IDQL: each of its selections (expectile weights, softmax over Q, arg-max)
chooses better actions than its behaviour model samples, samples only what its weights allow, and is saved with
the model. DiffusionBC: no critic at all. What every algorithm owes (learning or cloning on the good/bad task,
save/load, the actor's learning-rate decay...) is in the shared suite (tests/test_algorithms.py).
"""

import numpy as np
import pytest
import torch as th

from sb3_coql.common.losses import expectile_weight
from sb3_coql.common.selection import select_by_energy
from sb3_coql.diffusion_bc import DiffusionBC
from sb3_coql.idql import IDQL
from tests.algorithm_cases import OBSERVATIONS, assert_same_rollout, make_model
from tests.good_bad import GOOD_RADIUS, fraction_good, good_action

SELECTIONS = ["expectile", "softmax", "argmax"]
# IDQL's arg-max trusts Q only among actions near the data, and a ReLU critic extrapolates above 1 past the
# good action: the behaviour model must be sharp first. With SMALL_NETWORKS at 1e-3 it is not after 1500
# steps (IDQL then scores 0.1-0.8 over four seeds); at 3e-3 with a constant rate (the cosine decay is meant
# for runs of millions of steps) 1000 steps give >= 0.99 on each.
IDQL_SETTINGS = {"learning_rate": 3e-3, "actor_lr_decay": False}
IDQL_STEPS = 1000
# Share of rewarded actions every selection must reach, where the data has half.
IMPROVEMENT_THRESHOLD = 0.8
N_EVAL_OBSERVATIONS = 1000  # stochastic choices are compared on many observations, so noise does not decide


def stochastic_fraction_good(actions_of, seed: int = 7) -> float:
    observations = np.random.default_rng(seed).uniform(-1, 1, (N_EVAL_OBSERVATIONS, 2)).astype(np.float32)
    actions = actions_of(observations)
    return float(np.mean(np.linalg.norm(actions - good_action(observations), axis=1) < GOOD_RADIUS))


def behaviour_samples(model: IDQL):
    """One unselected action per observation from IDQL's diffusion model: what IDQL would do without its critic."""
    generator = th.Generator().manual_seed(0)

    def actions_of(observations: np.ndarray) -> np.ndarray:
        with th.no_grad():
            features = model.policy.observation_features(th.as_tensor(observations))
            return model.policy.sample_actions(features, generator).numpy()  # the action box is [-1, 1]

    return actions_of


def test_every_idql_selection_chooses_better_than_its_behaviour_model(good_bad_env, good_bad_dataset):
    """Training does not depend on the selection: one IDQL model is trained and its selection switched."""
    model = make_model(IDQL, good_bad_env, good_bad_dataset, **IDQL_SETTINGS).learn(IDQL_STEPS)
    behaviour = stochastic_fraction_good(behaviour_samples(model))
    for selection in SELECTIONS:
        model.policy.selection = selection
        assert fraction_good(model) >= IMPROVEMENT_THRESHOLD, selection
        chosen = stochastic_fraction_good(lambda obs: model.predict(obs, deterministic=False)[0])
        if selection == "argmax":
            assert chosen >= IMPROVEMENT_THRESHOLD
        else:
            # Sampling by weights keeps bad candidates possible (weight 1 - tau, or exp(Q) with Q ~ 0), but
            # the choice must still be better than the candidates it is made from.
            assert chosen > behaviour + 0.05, selection


@pytest.mark.parametrize("selection", SELECTIONS)
def test_the_selection_is_saved_with_the_model(selection, tmp_path, good_bad_env, good_bad_dataset):
    model = make_model(IDQL, good_bad_env, good_bad_dataset, selection=selection)
    model.learn(5)
    _, state = model.predict(OBSERVATIONS)
    model.save(tmp_path / "idql")
    loaded = IDQL.load(tmp_path / "idql")
    assert loaded.policy.selection == selection
    assert_same_rollout(loaded, model, state)


def test_diffusion_bc_has_no_critic(good_bad_env, good_bad_dataset):
    model = make_model(DiffusionBC, good_bad_env, good_bad_dataset)
    assert not hasattr(model.policy, "critic") and not hasattr(model.policy, "value_net")
    assert model._optimizer_names() == ["actor.optimizer"]


def test_diffusion_bc_deterministic_action_is_a_mode_of_the_data_never_between_them(good_bad_env, good_bad_dataset):
    """The data has two modes per observation (good and its mirror image); a sample between them is neither.
    ``deterministic=True`` takes the densest of N samples: in one of the modes, where single samples stray."""
    model = make_model(DiffusionBC, good_bad_env, good_bad_dataset, learning_rate=3e-3, actor_lr_decay=False)
    model.learn(1500)
    observations = np.random.default_rng(7).uniform(-1, 1, (N_EVAL_OBSERVATIONS, 2)).astype(np.float32)

    def share_in_neither_mode(actions: np.ndarray) -> float:
        good = good_action(observations)
        distance = np.minimum(np.linalg.norm(actions - good, axis=1), np.linalg.norm(actions + good, axis=1))
        return float(np.mean(distance >= GOOD_RADIUS))

    sampled = share_in_neither_mode(model.predict(observations, deterministic=False)[0])
    modes = share_in_neither_mode(model.predict(observations, deterministic=True)[0])
    assert modes <= 0.01 and modes < sampled, f"densest of N: {modes:.3f} in neither mode, one sample: {sampled:.3f}"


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
