"""Energy-based selection among the N candidates: the softmax over raw Q and the scale-free softmax over Q
standardised over the candidates (``standardize_selection``), its save/load and its default; and the densest
candidate, a critic-free policy's mode."""

import inspect

import numpy as np
import pytest
import torch as th

from sb3_coql import EDP, IDQL, CoQL, DiffusionBC, DiffusionQL
from sb3_coql.common.policies import DiffusionPolicy
from sb3_coql.common.selection import (
    densest_candidates,
    select_by_energy,
    selection_probabilities,
    standardize_scores,
)
from tests.algorithm_cases import OBSERVATIONS, assert_same_rollout, make_model

N_CANDIDATES = 8
# Positive affine transforms a * Q + b of the scores: a reward scale of 10 and one of 1/10, each with a shift.
AFFINE_TRANSFORMS = [(10.0, 5.0), (0.1, -3.0)]
SELECTING_ALGORITHMS = [CoQL, DiffusionQL, EDP, IDQL]


def _scores(batch_size: int = 400, seed: int = 0) -> th.Tensor:
    return th.randn(batch_size, N_CANDIDATES, generator=th.Generator().manual_seed(seed), dtype=th.float64)


def _candidates(batch_size: int) -> th.Tensor:
    """Candidate i is the action [i], so the chosen action is the chosen index."""
    return th.arange(float(N_CANDIDATES), dtype=th.float64).reshape(1, N_CANDIDATES, 1).expand(batch_size, -1, 1)


def _choices(scores: th.Tensor, temperature: float, standardize: bool, seed: int = 1) -> th.Tensor:
    generator = th.Generator().manual_seed(seed)
    chosen = select_by_energy(_candidates(len(scores)), scores, temperature, False, generator, standardize=standardize)
    return chosen.squeeze(1).long()


def _effective_candidates(probabilities: th.Tensor) -> th.Tensor:
    return 1.0 / probabilities.pow(2).sum(dim=1)


@pytest.mark.parametrize(("scale", "shift"), AFFINE_TRANSFORMS)
def test_standardised_selection_is_invariant_to_positive_affine_transforms_of_q(scale, shift):
    scores = _scores()
    transformed = scale * scores + shift
    th.testing.assert_close(
        selection_probabilities(transformed, 1.0, standardize=True),
        selection_probabilities(scores, 1.0, standardize=True),
        atol=1e-4,
        rtol=0,
    )
    assert th.equal(_choices(transformed, 1.0, True), _choices(scores, 1.0, True))
    # The raw softmax at the same temperature is another distribution: nearer the arg-max at scale 10 (fewer
    # effective candidates), nearer uniform at 1/10 (more), so the same seed makes other choices.
    raw, raw_transformed = selection_probabilities(scores, 1.0), selection_probabilities(transformed, 1.0)
    fewer = _effective_candidates(raw_transformed).mean() < _effective_candidates(raw).mean()
    assert fewer == (scale > 1)
    assert not th.equal(_choices(transformed, 1.0, False), _choices(scores, 1.0, False))


def test_standardised_scores_have_zero_mean_and_unit_spread_per_observation():
    z = standardize_scores(3.0 * _scores(5) - 7.0)
    th.testing.assert_close(z.mean(dim=1), th.zeros(5, dtype=z.dtype), atol=1e-9, rtol=0)
    th.testing.assert_close(z.std(dim=1, correction=0), th.ones(5, dtype=z.dtype), atol=1e-5, rtol=0)


@pytest.mark.parametrize("temperature", [1.0, 1e6])
def test_identical_scores_give_a_uniform_choice(temperature):
    scores = th.full((4000, N_CANDIDATES), 3.7)
    probabilities = selection_probabilities(scores, temperature, standardize=True)
    th.testing.assert_close(probabilities, th.full_like(scores, 1 / N_CANDIDATES))
    counts = th.bincount(_choices(scores, temperature, True), minlength=N_CANDIDATES).double()
    expected = len(scores) / N_CANDIDATES
    chi_square = ((counts - expected) ** 2 / expected).sum().item()
    # The 0.999 quantile of the chi-square law with N - 1 = 7 degrees of freedom: a uniform choice stays below it.
    assert chi_square < 24.3, counts.tolist()


@pytest.mark.parametrize("standardize", [False, True])
def test_one_candidate_is_always_chosen(standardize):
    scores = th.tensor([[2.5], [-1.0]])
    th.testing.assert_close(selection_probabilities(scores, 3.0, standardize), th.ones(2, 1))
    candidates = th.tensor([[[0.3, -0.2]], [[0.1, 0.9]]])
    chosen = select_by_energy(candidates, scores, 3.0, False, th.Generator().manual_seed(0), standardize=standardize)
    th.testing.assert_close(chosen, candidates[:, 0])


@pytest.mark.parametrize("standardize", [False, True])
@pytest.mark.parametrize("temperature", [0.0, 1.0, 100.0])
def test_deterministic_selection_is_the_argmax_for_every_setting(standardize, temperature):
    scores = _scores(50)
    chosen = select_by_energy(
        _candidates(50), scores, temperature, True, th.Generator().manual_seed(0), standardize=standardize
    )
    assert th.equal(chosen.squeeze(1).long(), scores.argmax(dim=1))


def test_raw_selection_is_unchanged_by_the_option():
    """standardize=False is the softmax over raw Q, as before the option existed."""
    scores = _scores(20).float()
    th.testing.assert_close(selection_probabilities(scores, 2.0), th.softmax(2.0 * scores, dim=1), atol=0, rtol=0)


# --- policies and algorithms --------------------------------------------------------------------------


def test_default_is_the_raw_softmax():
    """Chosen by benchmarks/results/selection_scale.md (DiffusionPolicy's docstring says why)."""
    assert inspect.signature(DiffusionPolicy.__init__).parameters["standardize_selection"].default is False
    for algo_class in SELECTING_ALGORITHMS:
        assert inspect.signature(algo_class.__init__).parameters["standardize_selection"].default is False, algo_class


@pytest.mark.parametrize("algo_class", SELECTING_ALGORITHMS, ids=lambda algo_class: algo_class.__name__)
def test_algorithms_pass_the_option_to_their_policy(algo_class, good_bad_env, good_bad_dataset):
    model = make_model(algo_class, good_bad_env, good_bad_dataset, standardize_selection=True)
    assert model.policy.standardize_selection is True
    assert model.policy_kwargs["standardize_selection"] is True
    assert make_model(algo_class, good_bad_env, good_bad_dataset).policy.standardize_selection is False


def _fix_scores(monkeypatch, policy, scores: th.Tensor) -> None:
    """Every observation's candidates get ``scores`` (N,), whatever the critic says."""
    monkeypatch.setattr(policy, "candidate_scores", lambda features, candidates: scores.expand(len(features), -1))


def _policy_choices(policy, n_draws: int = 2000) -> set[int]:
    features = th.zeros(n_draws, 2)
    candidates = th.arange(float(N_CANDIDATES)).reshape(1, N_CANDIDATES, 1).expand(n_draws, N_CANDIDATES, 1)
    chosen = policy.select_action(features, candidates, False, th.Generator().manual_seed(0))
    return set(chosen.squeeze(1).long().tolist())


def test_the_option_can_be_changed_on_a_policy(monkeypatch, good_bad_env, good_bad_dataset):
    """Q spread over 0..700 (a large reward scale): the raw softmax is the arg-max, the standardised one is not."""
    policy = make_model(CoQL, good_bad_env, good_bad_dataset, selection_temperature=1.0).policy
    _fix_scores(monkeypatch, policy, 100.0 * th.arange(float(N_CANDIDATES)))
    assert _policy_choices(policy) == {N_CANDIDATES - 1}
    policy.standardize_selection = True
    assert len(_policy_choices(policy)) >= 4


def test_idql_standardises_only_its_softmax_selection(monkeypatch, good_bad_env, good_bad_dataset):
    policy = make_model(IDQL, good_bad_env, good_bad_dataset, selection="softmax", standardize_selection=True).policy
    _fix_scores(monkeypatch, policy, 100.0 * th.arange(float(N_CANDIDATES)))
    assert len(_policy_choices(policy)) >= 4
    policy.selection = "argmax"
    assert _policy_choices(policy) == {N_CANDIDATES - 1}
    # The expectile weights read Q - V, not z: with tau = 1 only the candidates above V = 350 may be chosen.
    policy.selection, policy.expectile = "expectile", 1.0
    monkeypatch.setattr(policy.value_net, "forward", lambda features: th.full((len(features), 1), 350.0))
    assert _policy_choices(policy) == {4, 5, 6, 7}


@pytest.mark.parametrize("algo_class", [CoQL, IDQL], ids=lambda algo_class: algo_class.__name__)
def test_a_loaded_model_keeps_the_option_and_predicts_the_same(algo_class, tmp_path, good_bad_env, good_bad_dataset):
    settings = {"selection": "softmax"} if algo_class is IDQL else {}
    model = make_model(
        algo_class, good_bad_env, good_bad_dataset, standardize_selection=True, selection_temperature=3.0, **settings
    )
    model.learn(20)
    model.predict(OBSERVATIONS)
    model.save(tmp_path / "model")
    loaded = algo_class.load(tmp_path / "model")
    assert loaded.policy.standardize_selection is True and loaded.standardize_selection is True
    assert loaded.policy.selection_temperature == 3.0
    assert_same_rollout(loaded, model)
    # Changing it on the loaded model changes its stochastic choices, and not its arg-max.
    reference = algo_class.load(tmp_path / "model")
    loaded = algo_class.load(tmp_path / "model")
    loaded.policy.standardize_selection = False
    np.testing.assert_array_equal(
        loaded.predict(OBSERVATIONS, deterministic=True)[0], reference.predict(OBSERVATIONS, deterministic=True)[0]
    )
    assert not np.array_equal(loaded.predict(OBSERVATIONS)[0], reference.predict(OBSERVATIONS)[0])


def _two_modes_and_stragglers(seed: int = 0) -> tuple[th.Tensor, th.Tensor]:
    """20 candidates near each of (1, 1) and (-1, -1) and 3 spread between them (the mean of all of them is near
    the origin, where neither mode is); returns the candidates and which are stragglers."""
    generator = th.Generator().manual_seed(seed)
    modes = th.cat([th.full((20, 2), 1.0), th.full((20, 2), -1.0)]) + 0.05 * th.randn(40, 2, generator=generator)
    stragglers = th.tensor([[0.0, 0.1], [0.3, -0.2], [-0.4, 0.3]])
    candidates = th.cat([modes, stragglers])[th.randperm(43, generator=generator)]
    is_straggler = (candidates.abs() < 0.5).all(dim=1)
    return candidates.unsqueeze(0), is_straggler


def test_densest_candidate_lies_in_a_mode_and_no_straggler_is_kept_before_the_modes():
    candidates, is_straggler = _two_modes_and_stragglers()
    assert is_straggler.sum() == 3
    densest = densest_candidates(candidates, n_keep=1)[0, 0]
    assert (densest.abs() - 1.0).abs().max() < 0.2, f"the densest candidate {densest} is in neither mode"
    kept = densest_candidates(candidates, n_keep=40)[0]
    assert (kept.abs() > 0.5).all(), "a candidate between the modes ranks above one inside a mode"


def test_densest_candidates_do_not_depend_on_the_actions_scale():
    candidates, _ = _two_modes_and_stragglers(seed=3)
    th.testing.assert_close(densest_candidates(10.0 * candidates, n_keep=5), 10.0 * densest_candidates(candidates, 5))


def test_densest_candidates_rank_the_most_concentrated_component_first():
    # nav-slow-noisy's failure under the density filter: one speed per demonstration, its noisy actions scaled by it,
    # so the slowest demonstrations' actions are the densest and the densest half is the slow candidates.
    generator = th.Generator().manual_seed(0)
    speeds = th.tensor([0.2, 1.0]).repeat_interleave(32)
    actions = speeds[:, None] * (th.tensor([1.0, 0.0]) + 0.9 * th.randn(64, 2, generator=generator))
    kept = densest_candidates(actions.unsqueeze(0), n_keep=32)[0]
    slow = (kept.unsqueeze(1) == actions[:32].unsqueeze(0)).all(dim=2).any(dim=1)
    assert slow.float().mean() >= 0.8, f"only {slow.float().mean():.2f} of the densest half are slow candidates"


def test_densest_of_one_candidate_is_that_candidate():
    candidate = th.tensor([[[0.3, -0.7]]])
    th.testing.assert_close(densest_candidates(candidate, n_keep=1), candidate)


@pytest.mark.parametrize("n_neighbours", [0, 43])
def test_densest_candidates_refuse_a_neighbour_count_outside_the_candidates(n_neighbours):
    candidates, _ = _two_modes_and_stragglers()
    with pytest.raises(ValueError, match=r"n_neighbours must lie in \[1, 42\] for 43 candidates"):
        densest_candidates(candidates, n_keep=1, n_neighbours=n_neighbours)


@pytest.mark.parametrize("algo_class", [CoQL, IDQL, DiffusionBC], ids=lambda algo_class: algo_class.__name__)
def test_density_keep_fraction_hands_the_selection_only_the_densest_candidates(
    algo_class, monkeypatch, tmp_path, good_bad_env, good_bad_dataset
):
    model = make_model(algo_class, good_bad_env, good_bad_dataset, policy_kwargs={"density_keep_fraction": 0.9})
    model.save(tmp_path / "model")
    policy = algo_class.load(tmp_path / "model").policy
    assert policy.density_keep_fraction == 0.9
    candidates, _ = _two_modes_and_stragglers()
    monkeypatch.setattr(policy, "sample_candidates", lambda features, _: candidates.expand(len(features), -1, -1))
    handed: list[th.Tensor] = []
    select_action = policy.select_action

    def spy(features, kept, deterministic, generator):
        handed.append(kept)
        return select_action(features, kept, deterministic, generator)

    monkeypatch.setattr(policy, "select_action", spy)
    for deterministic in (False, True):
        policy.predict(OBSERVATIONS, deterministic=deterministic)
    assert [kept.shape[1] for kept in handed] == [round(0.9 * 43)] * 2
    assert all((kept.abs() > 0.5).all() for kept in handed), "a candidate between the modes reached the selection"


def test_density_keep_fraction_outside_zero_one_is_refused(good_bad_env, good_bad_dataset):
    with pytest.raises(ValueError, match=r"density_keep_fraction must lie in \(0, 1\] \(1: keep every candidate\)"):
        make_model(CoQL, good_bad_env, good_bad_dataset, policy_kwargs={"density_keep_fraction": 0.0})
