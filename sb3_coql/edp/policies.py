"""EDP's policy: Diffusion-QL's policy whose sampler takes a fixed number of DDIM steps for any T, so that
neither the critic's target nor inference pays for a long chain."""

from typing import Any

import torch as th

from sb3_coql.diffusion_ql.policies import DiffusionQLPolicy


class EDPPolicy(DiffusionQLPolicy):
    """
    Policy class for EDP: everything of :class:`~sb3_coql.diffusion_ql.policies.DiffusionQLPolicy`
    (EMA actor, twin Q, energy-based selection) with a sampler of bounded cost: the DDPM chain when T is
    at most ``n_sampling_steps``, else DDIM over ``n_sampling_steps`` steps (the shared
    :meth:`~sb3_coql.common.diffusion.DiffusionSchedule.sample`). The critic's target actions and
    ``predict``'s candidates both come from it; ``n_inference_steps`` overrides the number of steps of ``predict``.

    :param n_sampling_steps: most denoiser calls per sampled action (EDP's DPM-Solver uses 15)
    :param kwargs: the arguments of :class:`~sb3_coql.diffusion_ql.policies.DiffusionQLPolicy`
    """

    def __init__(self, *args: Any, n_sampling_steps: int = 15, **kwargs: Any):
        if n_sampling_steps < 1:
            raise ValueError(f"n_sampling_steps must be at least 1, got {n_sampling_steps}")
        self.n_sampling_steps = n_sampling_steps
        super().__init__(*args, **kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(n_sampling_steps=self.n_sampling_steps)
        return data

    @property
    def default_inference_steps(self) -> int:
        """At most ``n_sampling_steps``: a chain no longer than that is sampled exactly (DDPM), a longer one by DDIM."""
        return min(self.n_diffusion_steps, self.n_sampling_steps)

    def sample_target_actions(self, features: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        """a' ~ pi_EMA(. | s') in at most ``n_sampling_steps`` denoiser calls, for the critic's target."""
        return self.schedule.sample(self.actor_target, features, self.action_dim, generator, self.default_inference_steps)


MlpPolicy = EDPPolicy
