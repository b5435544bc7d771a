"""IDQL's policy: the shared diffusion policy whose candidates are re-weighted by the IQL critic at inference,
with IDQL's own expectile importance weights, a softmax over Q, or the arg-max."""

from typing import Any, Literal, get_args

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule

from sb3_coql.common.critics import ValueNetwork
from sb3_coql.common.losses import expectile_weight
from sb3_coql.common.policies import DiffusionPolicy
from sb3_coql.common.selection import select_by_energy

SelectionName = Literal["softmax", "expectile", "argmax"]
# IDQL's actor is optax.adamw(learning_rate=actor_lr), whose default weight decay is 1e-4; its Q and V are
# optax.adam (jaxrl5/agents/ddpm_iql_simple/ddpm_iql_learner.py:117-119, :130 and :145).
IDQL_ACTOR_WEIGHT_DECAY = 1e-4
# The optimizers whose decoupled weight decay AdamW adds: the actor's becomes an AdamW with the same arguments.
ADAM_CLASSES = (th.optim.Adam, th.optim.AdamW)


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

    The actor's optimizer is IDQL's AdamW with weight decay ``actor_weight_decay`` (its ``optax.adamw``, whose
    default is 1e-4, ddpm_iql_learner.py:117-119; decoupled, and scaled by the decayed learning rate as optax's);
    the critics keep ``optimizer_class``, Adam, as IDQL's. With ``value_layer_norm`` V normalises its input with a
    LayerNorm, as IDQL's (``value_layer_norm=True``, ddpm_iql_learner.py:71 and :140-143, jaxrl5/networks/mlp.py:
    34-35), which the zoo's D4RL entries set; off by default, as a LayerNorm over a navigation task's 2-D
    position would keep only the order of its coordinates.

    :param selection: how a candidate is chosen: "expectile", "softmax" or "argmax"
    :param expectile: tau of the expectile weights (the critic's expectile)
    :param use_actor_target: build the EMA actor and sample the candidates with it
    :param actor_weight_decay: decoupled weight decay of the actor, whose Adam becomes an AdamW with the other
        ``optimizer_kwargs`` (IDQL: 1e-4); 0: the actor takes ``optimizer_class`` as the critics do
    :param value_layer_norm: a LayerNorm of V's input features (IDQL's V; needs observations of 3 or more dimensions)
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
        actor_weight_decay: float = IDQL_ACTOR_WEIGHT_DECAY,
        value_layer_norm: bool = False,
        **kwargs: Any,
    ):
        if selection not in get_args(SelectionName):
            raise ValueError(f"Unknown selection {selection!r}: choose one of {list(get_args(SelectionName))}")
        if actor_weight_decay < 0:
            raise ValueError(f"actor_weight_decay must be >= 0, got {actor_weight_decay}. Fix: 1e-4 (IDQL) or 0.")
        optimizer_class = kwargs.get("optimizer_class", th.optim.Adam)
        if actor_weight_decay > 0 and optimizer_class not in ADAM_CLASSES:
            raise ValueError(
                f"actor_weight_decay={actor_weight_decay} makes the actor's Adam an AdamW, but optimizer_class is "
                f"{optimizer_class.__name__}. Fix: actor_weight_decay=0, with weight_decay in optimizer_kwargs if "
                f"{optimizer_class.__name__} takes it."
            )
        self.selection = selection
        self.expectile = expectile
        self.actor_weight_decay = actor_weight_decay
        self.value_layer_norm = value_layer_norm
        super().__init__(observation_space, action_space, lr_schedule, use_actor_target=use_actor_target, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        if self.actor_weight_decay > 0:
            kwargs = {**self.optimizer_kwargs, "weight_decay": self.actor_weight_decay}
            self.actor.optimizer = self.make_optimizer(self.actor, lr_schedule, th.optim.AdamW, kwargs)
        if self.value_layer_norm and self.use_value_function:
            # OfflinePolicy builds V without a LayerNorm; this one replaces it before any training. Built here, after
            # the actor, rather than once in OfflinePolicy: that would move V's initial weights in the seeded
            # random stream and change the results of every seeded run with value_layer_norm.
            self.value_net = ValueNetwork(
                self.features_dim, self.critic_net_arch, self.critic_activation_fn, layer_norm=True
            )
            self.value_net.optimizer = self.make_optimizer(self.value_net, lr_schedule)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            selection=self.selection,
            expectile=self.expectile,
            actor_weight_decay=self.actor_weight_decay,
            value_layer_norm=self.value_layer_norm,
        )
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
