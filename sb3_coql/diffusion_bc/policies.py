"""DiffusionBC's policy: the shared DDPM actor alone, without critics, so ``predict`` samples one action."""

from typing import Any

from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule

from sb3_coql.common.policies import DiffusionPolicy


class DiffusionBCPolicy(DiffusionPolicy):
    """
    Policy class for DiffusionBC: :class:`~sb3_coql.common.policies.DiffusionPolicy` without Q or V
    (``use_critic=False, use_value_function=False``). With no critic to score candidates, ``predict``
    runs the reverse chain once per observation. A diffusion policy has no tractable mode, so
    ``deterministic=True`` estimates it: it samples ``n_action_samples`` actions and takes the one where they are
    densest (a k-nearest-neighbour estimate, :func:`~sb3_coql.common.selection.densest_candidates`), never an
    average of modes. With chunks and ``coherence_keep_fraction < 1``, a replan within an episode samples
    ``n_action_samples`` chunks and takes one of those closest to the previous chunk's unexecuted actions (with
    ``deterministic=True``, the densest of those).

    :param observation_space: Observation space
    :param action_space: Action space (a Box)
    :param lr_schedule: Learning rate schedule (could be constant)
    :param kwargs: the actor and optimizer arguments of :class:`~sb3_coql.common.policies.DiffusionPolicy`
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Box, lr_schedule: Schedule, **kwargs: Any):
        # Forced rather than defaulted: a saved policy passes both flags back in its constructor parameters.
        kwargs.update(use_critic=False, use_value_function=False)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)


MlpPolicy = DiffusionBCPolicy
