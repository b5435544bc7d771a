"""What a trained model's critic and actor weights say about a batch of the dataset's own transitions.

Shared by the diagnosis benchmarks (``navigation_coql_stability.py``, ``d4rl_critic_diagnosis.py``): the weights are
computed by the algorithms' own functions (``CoQL.denoising_weights``, ``advantage_weights`` as IQL calls it), on a
generator of the probe's, so probing never moves the training RNG.
"""

from typing import Any

import numpy as np
import torch as th

from sb3_coql.common.losses import advantage_weights


def coql_data_weights(
    model, features: th.Tensor, actions: th.Tensor, generator: th.Generator
) -> tuple[th.Tensor, th.Tensor]:
    """
    Eq. 11's weights exactly as ``CoQL._train_actor`` computes them on ``(features, actions)``: one noise level t per
    row, the denoiser's prediction at t, one reverse step, Q~ at t - 1 against V.

    :return: ``(t, weights)``, both of shape (batch,)
    """
    with th.no_grad():
        t, training_noise, noisy, predicted_noise = model.policy.noised_prediction(features, actions, generator)
        noise = th.randn(noisy.shape, device=noisy.device, generator=generator)
        weights = model.denoising_weights(features, t, noisy, predicted_noise, noise, actions, training_noise)
        return t, weights.squeeze(-1)


def actor_weights(model, features: th.Tensor, actions: th.Tensor, generator: th.Generator) -> np.ndarray | None:
    """
    The weight each transition gets in the model's actor loss: CoQL's Eq. 11 (with or without its consistent
    critic), IQL's exp(beta (Q - V)) (Eq. 8); None for an actor trained without per-transition weights.
    """
    algorithm = type(model).__name__
    if algorithm == "CoQL":
        return coql_data_weights(model, features, actions, generator)[1].cpu().numpy().astype(np.float64)
    if algorithm == "IQL":
        with th.no_grad():
            q_value, value = model.policy.q_value(features, actions), model.value_net(features)
            weights = advantage_weights(q_value, value, model.temperature, model.max_weight)
        return weights.squeeze(-1).cpu().numpy().astype(np.float64)
    return None


def denoising_errors(model, features: th.Tensor, actions: th.Tensor, generator: th.Generator) -> dict[int, float]:
    """How well the actor's denoiser fits ``actions`` (scaled, as in training): the unweighted mean
    ||eps - eps_theta(a_t, t, s)||^2 per noise level t, t and eps drawn from ``generator``."""
    with th.no_grad():
        t, noise, _, predicted = model.policy.noised_prediction(features, actions, generator)
        error = ((noise - predicted) ** 2).mean(dim=-1).cpu().numpy()
    steps = t.cpu().numpy()
    return {int(step): float(error[steps == step].mean()) for step in np.unique(steps)}


def weight_concentration(weights: np.ndarray, max_weight: float) -> dict[str, float]:
    """Mean, max, share clipped at ``max_weight``, effective sample share (sum w)^2 / (n sum w^2) and the share of the
    total weight on the heaviest 1 % of the rows."""
    top = np.sort(weights)[::-1][: max(1, len(weights) // 100)]
    return {
        "weight_mean": float(weights.mean()),
        "weight_max": float(weights.max()),
        "clipped_share": float(np.mean(weights >= max_weight * (1 - 1e-6))),
        "effective_sample_share": float(weights.sum() ** 2 / (len(weights) * np.sum(weights**2))),
        "top1pct_weight_share": float(top.sum() / weights.sum()),
    }


def data_advantages(model, features: th.Tensor, actions: th.Tensor) -> dict[str, np.ndarray]:
    """Q(s, a) (min of the target twins, what the model acts on) and, where the model has one, V(s) and Q - V."""
    with th.no_grad():
        q_value = model.policy.q_value(features, actions).squeeze(-1)
        values: dict[str, Any] = {"q": q_value.cpu().numpy().astype(np.float64)}
        value_net = getattr(model, "value_net", None)
        if value_net is not None:
            value = value_net(features).squeeze(-1)
            values["v"] = value.cpu().numpy().astype(np.float64)
            values["advantage"] = values["q"] - values["v"]
    return values
