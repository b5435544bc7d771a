"""Energy-based action selection (Section 4.4): pick one of N candidate actions by a softmax over their Q-values;
and the candidates where the policy's samples are densest (the mode of a policy without a critic, and the share of
the candidates any selection may keep, ``density_keep_fraction``)."""

import math

import torch as th

# Added to the candidates' standard deviation before dividing by it: N equal scores (std 0) standardise to N zeros,
# a uniform choice, never a division by zero; small enough to leave any spread a critic produces unchanged.
STANDARDIZE_EPS = 1e-6


def standardize_scores(scores: th.Tensor, eps: float = STANDARDIZE_EPS) -> th.Tensor:
    """
    z = (Q - mean_N Q) / (std_N Q + eps) over the N candidates of each observation (the population std, so N = 1
    gives z = 0). z is invariant to any positive affine transform a * Q + b (a > 0) of the scores.

    :param scores: Q-values, shape (batch, n_candidates)
    :param eps: added to the std so that equal scores give zeros
    :return: the standardised scores, same shape
    """
    mean = scores.mean(dim=1, keepdim=True)
    std = scores.std(dim=1, keepdim=True, correction=0)
    return (scores - mean) / (std + eps)


def selection_probabilities(scores: th.Tensor, temperature: float, standardize: bool = False) -> th.Tensor:
    """
    The probability of choosing each candidate: softmax(temperature * Q), or softmax(temperature * z) with
    ``standardize``, z being Q standardised over the candidates of its observation (:func:`standardize_scores`).

    A softmax over raw Q depends on the scale of the rewards (``reward_scale``, ``normalize_returns``, the dataset's
    units): one temperature is nearly the arg-max for one dataset and nearly uniform for another. Over z the same
    temperature gives the same sharpness for every reward scale.

    :param scores: Q-values, shape (batch, n_candidates)
    :param temperature: inverse temperature of the softmax; 0 is uniform
    :param standardize: standardise the scores over the candidates first
    :return: probabilities, shape (batch, n_candidates), each row summing to 1
    """
    if standardize:
        scores = standardize_scores(scores)
    return th.softmax(temperature * scores, dim=1)


def select_by_energy(
    candidates: th.Tensor,
    scores: th.Tensor,
    temperature: float,
    deterministic: bool,
    generator: th.Generator | None = None,
    weights: th.Tensor | None = None,
    standardize: bool = False,
) -> th.Tensor:
    """
    Choose one candidate per observation.

    :param candidates: sampled actions, shape (batch, n_candidates, action_dim)
    :param scores: their Q-values, shape (batch, n_candidates)
    :param temperature: inverse temperature of the softmax; 0 picks uniformly among the candidates
    :param deterministic: take the arg-max instead of sampling
    :param generator: the model's seeded generator, so a seeded model repeats its choices
    :param weights: non-negative sampling weights (batch, n_candidates) used instead of the softmax
        (IDQL's expectile weights); a row of zeros takes the arg-max
    :param standardize: softmax over the scores standardised over the candidates of each observation, so that
        ``temperature`` means the same sharpness whatever the reward scale (:func:`selection_probabilities`);
        neither the arg-max nor ``weights`` use it
    :return: the chosen actions, shape (batch, action_dim)
    """
    if deterministic:
        index = scores.argmax(dim=1)
    else:
        if weights is None:
            probabilities = selection_probabilities(scores, temperature, standardize)
        else:
            best = th.nn.functional.one_hot(scores.argmax(dim=1), scores.shape[1]).to(weights.dtype)
            probabilities = th.where(weights.sum(dim=1, keepdim=True) > 0, weights, best)
        index = th.multinomial(probabilities, 1, generator=generator).squeeze(1)
    return candidates[th.arange(candidates.shape[0], device=candidates.device), index]


def default_n_neighbours(n_candidates: int) -> int:
    """k = round(sqrt(N)), the usual choice for a k-nearest-neighbour density estimate from N samples
    (Loftsgaarden and Quesenberry, 1965), at most N - 1."""
    return max(0, min(n_candidates - 1, round(math.sqrt(n_candidates))))


def densest_candidates(candidates: th.Tensor, n_keep: int, n_neighbours: int | None = None) -> th.Tensor:
    """
    The ``n_keep`` candidates of highest estimated density among the N samples of each observation: a
    k-nearest-neighbour estimate, density ~ 1 / r_k^d with r_k the distance to the k-th nearest other candidate,
    so the smallest r_k first. No bandwidth to choose: r_k adapts to the samples' spread, and the ranking does not
    change with the actions' scale.

    Used as the mode of a diffusion policy without a critic (``deterministic=True``): a sample between two modes
    of the data (e.g. the two slits of the navigation task, where the data has no action) has few neighbours and
    is not chosen, while the mean of the samples would be exactly such an action.

    :param candidates: sampled actions (or flat chunks), shape (batch, N, action_dim)
    :param n_keep: how many candidates to keep per observation, 1 <= n_keep <= N
    :param n_neighbours: k (default :func:`default_n_neighbours`), 1 <= k < N
    :return: the kept candidates, shape (batch, n_keep, action_dim), densest first
    """
    n_candidates = candidates.shape[1]
    if n_neighbours is None:
        n_neighbours = default_n_neighbours(n_candidates)
    if n_candidates > 1 and not 1 <= n_neighbours < n_candidates:
        raise ValueError(
            f"n_neighbours must lie in [1, {n_candidates - 1}] for {n_candidates} candidates, got {n_neighbours}"
        )
    # Exact distances (not the matrix-product form) so that equal candidates are at distance 0 and ties repeat.
    distances = th.cdist(candidates, candidates, compute_mode="donot_use_mm_for_euclid_dist")
    # Column 0 of each sorted row is the candidate itself, at distance 0.
    radius = distances.sort(dim=2).values[:, :, min(n_neighbours, n_candidates - 1)]
    index = radius.topk(n_keep, dim=1, largest=False).indices
    return th.gather(candidates, 1, index.unsqueeze(-1).expand(-1, -1, candidates.shape[-1]))
