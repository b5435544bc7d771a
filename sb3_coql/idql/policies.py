"""IDQL's policy: the shared diffusion policy whose candidates are re-weighted by the IQL critic at inference,
with IDQL's own expectile importance weights, a softmax over Q, or the arg-max."""

from typing import Any, Literal, get_args

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule

from sb3_coql.common.losses import expectile_weight
from sb3_coql.common.policies import DiffusionPolicy
from sb3_coql.common.selection import select_by_energy

SelectionName = Literal["softmax", "expectile", "argmax"]


class IDQLPolicy(DiffusionPolicy):
    """
    Policy class for IDQL: everything of :class:`~sb3_coql.common.policies.DiffusionPolicy`, with the
    choice among the ``n_action_samples`` candidates made by ``selection``:

    - "expectile": sample proportionally to IDQL's weight |tau - 1(Q - V < 0)| (``sample_implicit_policy``)
    - "softmax": sample from softmax(``selection_temperature`` * Q), the energy-based selection of Section 4.4
      (over Q standardised over the candidates with ``standardize_selection``, which the other two ignore)
    - "argmax": always the candidate of highest Q

    ``deterministic=True`` takes the arg-max of Q for every mode, which is how IDQL's code evaluates.

    With ``use_actor_target`` the candidates come from ``actor_target``, an exponential moving average of the
    noise-prediction network that IDQL samples with (``target_score_model``, ddpm_iql_simple/ddpm_iql_learner.py:
    121-124 and :282-283); it is saved with the policy, has no optimizer and always runs in evaluation mode.

    :param selection: how a candidate is chosen: "expectile", "softmax" or "argmax"
    :param expectile: tau of the expectile weights (the critic's expectile)
    :param use_actor_target: build the EMA actor and sample the candidates with it
    :param kwargs: the arguments of :class:`~sb3_coql.common.policies.DiffusionPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        selection: SelectionName = "expectile",
        expectile: float = 0.7,
        use_actor_target: bool = False,
        **kwargs: Any,
    ):
        if selection not in get_args(SelectionName):
            raise ValueError(f"Unknown selection {selection!r}: choose one of {list(get_args(SelectionName))}")
        self.selection = selection
        self.expectile = expectile
        super().__init__(observation_space, action_space, lr_schedule, use_actor_target=use_actor_target, **kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(selection=self.selection, expectile=self.expectile)
        return data

    def sample_actions(self, features: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        """One action per row of ``features`` from the EMA actor when there is one (IDQL's sampler), else the actor."""
        if not self.use_actor_target:
            return super().sample_actions(features, generator)
        return self.schedule.sample(self.actor_target, features, self.action_dim, generator, self.n_inference_steps)

    def select_action(
        self, features: th.Tensor, candidates: th.Tensor, deterministic: bool, generator: th.Generator
    ) -> th.Tensor:
        if self.selection == "softmax":
            return super().select_action(features, candidates, deterministic, generator)
        scores = self.candidate_scores(features, candidates)
        if deterministic or self.selection == "argmax":
            return select_by_energy(candidates, scores, self.selection_temperature, True, generator)
        # IDQL's implicit policy: behaviour samples re-weighted by w = |tau - 1(Q - V < 0)| (sample_implicit_policy).
        # V(s) has shape (batch, 1): it broadcasts over the candidates of its observation.
        weights = expectile_weight(scores - self.value_net(features), self.expectile)
        return select_by_energy(candidates, scores, self.selection_temperature, False, generator, weights=weights)


MlpPolicy = IDQLPolicy
