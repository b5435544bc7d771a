"""CoQL's policy: the shared diffusion policy plus the consistent critic Q~(s, a_t, t) and its EMA target."""

import copy
import math
from typing import Any, Literal, get_args

import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_coql.common.diffusion import Guidance, create_time_embedding
from sb3_coql.common.policies import DiffusionPolicy

# Consistency models (Song et al. 2023) scale c_skip / c_out by the data's standard deviation; actions live in [-1, 1].
ACTION_SIGMA_DATA = 0.5

ConsistentCriticPrior = Literal["zero", "value"]


class ConsistentCritic(nn.Module):
    """
    Q~_phi(s, a_t, t) = c_skip(t) Q(s, a_t) + c_out(t) F_phi(s, a_t, t)  (Eq. 9).

    The time variable is the noise level sigma_t of the DDPM step (sigma_0 = 0), so c_skip(0) = 1 and
    c_out(0) = 0: at t = 0 the consistent critic is exactly the original critic Q.

    With a prior (``value`` passed to ``forward``), Q~ = c_skip Q(s, a_t) + (1 - c_skip) V(s) + c_out F: the same
    Eq. 9 with F offset by (1 - c_skip) V / c_out, so that before F has learned anything Q~ moves from Q at t = 0 to
    V(s), the value of the state when its action is unknown, as the noise grows, instead of to c_out F ~ 0.

    :param features_dim: size of the observation features
    :param action_dim: size of the (flattened) action or action chunk
    :param net_arch: hidden layer sizes of F
    :param activation_fn: activation of F
    :param time_embedding_dim: size of the diffusion-step embedding
    """

    def __init__(
        self,
        features_dim: int,
        action_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module],
        time_embedding_dim: int = 16,
    ):
        super().__init__()
        self.time_embedding = create_time_embedding(time_embedding_dim, activation_fn)
        self.residual = nn.Sequential(
            *create_mlp(features_dim + action_dim + time_embedding_dim, 1, net_arch, activation_fn)
        )

    @staticmethod
    def boundary_coefficients(noise_level: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """c_skip and c_out of consistency models: (1, 0) at noise level 0, (0, sigma_data) as it grows."""
        norm = noise_level.pow(2) + ACTION_SIGMA_DATA**2
        return ACTION_SIGMA_DATA**2 / norm, noise_level * ACTION_SIGMA_DATA / norm.sqrt()

    def forward(
        self,
        features: th.Tensor,
        noisy_action: th.Tensor,
        t: th.Tensor,
        noise_level: th.Tensor,
        q_value: th.Tensor,
        value: th.Tensor | None = None,
    ) -> th.Tensor:
        """
        :param q_value: Q(s, a_t) from the original critic, shape (batch, 1); it is not trained by this module
        :param noise_level: sigma_t of each sample, shape (batch,)
        :param value: V(s), shape (batch, 1), the prior Q~ tends to as the noise grows (None: 0, Eq. 9 as printed)
        """
        c_skip, c_out = self.boundary_coefficients(noise_level.unsqueeze(-1))
        residual = self.residual(th.cat([features, noisy_action, self.time_embedding(t)], dim=-1))
        prior = 0.0 if value is None else (1 - c_skip) * value
        return c_skip * q_value + prior + c_out * residual


class CoQLPolicy(DiffusionPolicy):
    """
    Policy class for CoQL: everything of :class:`~sb3_coql.common.policies.DiffusionPolicy` plus the
    consistent critic that scores noisy actions at any diffusion step.

    Two uses of Q~ at inference go beyond the paper (both off by default, both saved with the model and changeable
    on a loaded one, ``model.policy.guidance_scale = 0.5``):

    - **value-guided denoising** (``guidance_scale`` lambda > 0): every reverse step adds lambda grad_a Q~(s, a_t, t)
      to the score (classifier guidance), so the chain samples approximately pi(a | s) exp(lambda Q(s, a)); lambda is
      an inverse temperature in the units of Q, the same at every t (QGPO's intermediate energy, Lu et al. 2023, which
      CoQL trains anyway). It composes with the energy-based selection over the guided candidates.
    - **early pruning** (``prune_keep_fraction`` < 1): all N candidates take the first ``prune_after_steps`` reverse
      steps, Q~ scores them there, and only the best ``ceil(fraction N)`` are denoised to the end, so a selection
      costs N p + ceil(fraction N) (S - p) denoiser calls instead of N S (S = ``n_inference_steps``, p the
      pruning step).

    :param use_consistent_critic: build the consistent critic; ``False`` is the paper's "No Consistent Critic"
        ablation, which scores noisy actions with Q itself
    :param consistent_critic_net_arch: hidden layers of F in Q~ = c_skip Q + c_out F (default: ``critic_net_arch``)
    :param consistent_critic_prior: what Q~ tends to as the noise grows before F has learned a correction: ``"zero"``
        (Eq. 9 as printed, c_skip Q + c_out F) or ``"value"`` (c_skip Q + (1 - c_skip) V(s) + c_out F, see
        :class:`ConsistentCritic`); with returns far from 0 "zero" starts Q~ - V at about -V at high noise, which
        clips the advantage weights of the noisiest steps at ``max_weight``
    :param guidance_scale: lambda of value-guided denoising; 0 (default) samples the policy itself
    :param prune_keep_fraction: share of the N candidates kept after ``prune_after_steps``; 1 (default) keeps all
    :param prune_after_steps: reverse steps every candidate takes before pruning (default: half of
        ``n_inference_steps``, rounded down, at least 1)
    :param kwargs: the arguments of :class:`~sb3_coql.common.policies.DiffusionPolicy`
    """

    def __init__(
        self,
        *args: Any,
        use_consistent_critic: bool = True,
        consistent_critic_net_arch: list[int] | None = None,
        consistent_critic_prior: ConsistentCriticPrior = "zero",
        guidance_scale: float = 0.0,
        prune_keep_fraction: float = 1.0,
        prune_after_steps: int | None = None,
        **kwargs: Any,
    ):
        if guidance_scale < 0:
            raise ValueError(f"guidance_scale must be >= 0 (0: no guidance), got {guidance_scale}")
        if consistent_critic_prior not in get_args(ConsistentCriticPrior):
            raise ValueError(
                f"Unknown consistent_critic_prior {consistent_critic_prior!r}: choose one of "
                f"{list(get_args(ConsistentCriticPrior))}"
            )
        if not 0.0 < prune_keep_fraction <= 1.0:
            raise ValueError(f"prune_keep_fraction must lie in (0, 1] (1: no pruning), got {prune_keep_fraction}")
        self.use_consistent_critic = use_consistent_critic
        self.consistent_critic_net_arch = consistent_critic_net_arch
        self.consistent_critic_prior = consistent_critic_prior
        self.guidance_scale = guidance_scale
        self.prune_keep_fraction = prune_keep_fraction
        self.prune_after_steps = prune_after_steps
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        if self.consistent_critic_net_arch is None:
            self.consistent_critic_net_arch = self.critic_net_arch
        if self.use_consistent_critic:
            self.consistent_critic = ConsistentCritic(
                self.features_dim,
                self.action_dim,
                self.consistent_critic_net_arch,
                self.critic_activation_fn,
                self.time_embedding_dim,
            )
            self.consistent_critic.optimizer = self.make_optimizer(self.consistent_critic, lr_schedule)
            # The consistency target network (Eq. 10) is an EMA of Q~, as in consistency models.
            self.consistent_critic_target = copy.deepcopy(self.consistent_critic)
            self.consistent_critic_target.requires_grad_(False)
            self.consistent_critic_target.train(False)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            use_consistent_critic=self.use_consistent_critic,
            consistent_critic_net_arch=self.consistent_critic_net_arch,
            consistent_critic_prior=self.consistent_critic_prior,
            guidance_scale=self.guidance_scale,
            prune_keep_fraction=self.prune_keep_fraction,
            prune_after_steps=self.prune_after_steps,
        )
        return data

    def consistent_q_value(
        self, features: th.Tensor, noisy_actions: th.Tensor, t: th.Tensor, target: bool = False
    ) -> th.Tensor:
        """
        Q~(s, a_t, t) (Eq. 9); with the ablation, Q(s, a_t) itself.

        The Q(s, a_t) inside Q~ comes from the target critic and is never trained here.
        """
        with th.no_grad():
            q_value = self.q_value(features, noisy_actions)
        if not self.use_consistent_critic:
            return q_value
        network = self.consistent_critic_target if target else self.consistent_critic
        return network(features, noisy_actions, t, self.schedule.noise_levels[t], q_value, self._prior(features))

    def _prior(self, features: th.Tensor) -> th.Tensor | None:
        """V(s) for the "value" prior of Q~ (no gradient: Q~'s loss never trains V), None for "zero"."""
        if self.consistent_critic_prior == "zero":
            return None
        with th.no_grad():
            return self.value_net(features)

    def value_guidance(self, features: th.Tensor) -> Guidance | None:
        """lambda grad_a Q~(s, a_t, t) for the sampler (None without guidance), computed with gradients in any mode."""
        if self.guidance_scale == 0:
            return None

        def guidance(noisy_actions: th.Tensor, t: th.Tensor) -> th.Tensor:
            with th.enable_grad():
                actions = noisy_actions.detach().requires_grad_(True)
                # Q~ = c_skip Q + c_out F, differentiated through both terms (consistent_q_value detaches Q).
                value = self.q_value(features, actions)
                if self.use_consistent_critic:
                    noise_level = self.schedule.noise_levels[t]
                    value = self.consistent_critic(features, actions, t, noise_level, value, self._prior(features))
                (gradient,) = th.autograd.grad(value.sum(), actions)
            return self.guidance_scale * gradient

        return guidance

    def sample_actions(self, features: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        """One action per row of ``features``; guided by Q~ when ``guidance_scale`` > 0."""
        return self.schedule.sample(
            self.actor, features, self.action_dim, generator, self.n_inference_steps, self.value_guidance(features)
        )

    def pruning_step_count(self) -> int:
        """p, the reverse steps every candidate takes before pruning."""
        if self.prune_after_steps is not None:
            return min(max(self.prune_after_steps, 0), self.n_inference_steps)
        return max(self.n_inference_steps // 2, 1)

    def sample_candidates(self, features: th.Tensor, generator: th.Generator) -> th.Tensor:
        """
        The candidates the selection chooses among, shape (batch, n_kept, action_dim): all N finished samples, or
        with pruning the best ``ceil(prune_keep_fraction N)`` by Q~ after ``pruning_step_count()`` steps, finished.
        """
        if self.prune_keep_fraction >= 1.0:
            return super().sample_candidates(features, generator)
        batch_size, n_candidates = features.shape[0], self.n_action_samples
        n_kept = math.ceil(self.prune_keep_fraction * n_candidates)
        repeated = features.repeat_interleave(n_candidates, dim=0)
        steps = self.schedule.sampling_steps(self.n_inference_steps)
        ddim = self.schedule.is_ddim(self.n_inference_steps)
        early, late = steps[: self.pruning_step_count()], steps[self.pruning_step_count() :]
        noisy = th.randn(repeated.shape[0], self.action_dim, device=features.device, generator=generator)
        guidance = self.value_guidance(repeated)
        noisy = self.schedule.denoise(self.actor, repeated, noisy, early, ddim, generator, guidance)
        step = early[-1][1] if early else steps[0][0]
        t = th.full((repeated.shape[0],), step, device=features.device, dtype=th.long)
        scores = self.consistent_q_value(repeated, noisy, t).reshape(batch_size, n_candidates)
        # The kept candidates stay in their original order, so keeping all of them changes nothing.
        kept = scores.topk(n_kept, dim=1).indices.sort(dim=1).values
        kept_rows = kept.unsqueeze(-1).expand(-1, -1, self.action_dim)
        noisy = noisy.reshape(batch_size, n_candidates, -1).gather(1, kept_rows)
        kept_features = features.repeat_interleave(n_kept, dim=0)
        finished = self.schedule.denoise(
            self.actor, kept_features, noisy.flatten(0, 1), late, ddim, generator, self.value_guidance(kept_features)
        )
        return finished.reshape(batch_size, n_kept, self.action_dim)

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        if self.use_consistent_critic:
            self.consistent_critic_target.train(False)


MlpPolicy = CoQLPolicy
