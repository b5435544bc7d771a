"""DDPM machinery shared by every diffusion policy of the package: noise schedules, forward noising,
the reverse step, full DDPM sampling, strided DDIM sampling in fewer steps, and the time-conditioned
noise-prediction network."""

import math
from collections.abc import Callable, Mapping
from typing import Any, Literal

import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from sb3_coql.common.torch_layers import build_denoiser

BetaScheduleName = Literal["linear", "cosine", "vp"]
# guidance(a_t, t): the gradient, with respect to the noisy action, of the log-weight a guided sampler adds.
Guidance = Callable[[th.Tensor, th.Tensor], th.Tensor]

# DDPM (Ho et al. 2020) linear schedule end points, as Diffusion-QL uses them for any T.
LINEAR_BETA_START = 1e-4
LINEAR_BETA_END = 2e-2
# Improved DDPM (Nichol & Dhariwal 2021): offset that keeps beta_1 from vanishing, and the cap on beta.
COSINE_OFFSET = 0.008
MAX_BETA = 0.999
# Variance-preserving SDE discretisation (Song et al. 2021) used by Diffusion-QL's default "vp" schedule.
VP_BETA_MIN = 0.1
VP_BETA_MAX = 10.0
MAX_DIFFUSION_STEPS = 1000


# The most signal alpha-bar_T that step T may keep: beyond it N(0, I) is no sample of the chain's end (DDPM's
# linear betas reach it only from T = 70; VP and cosine at any T).
MAX_TERMINAL_ALPHA_CUMPROD = 0.5


def linear_beta_schedule(n_steps: int) -> th.Tensor:
    """Betas rising linearly from 1e-4 to 2e-2 (DDPM)."""
    return th.linspace(LINEAR_BETA_START, LINEAR_BETA_END, n_steps, dtype=th.float64)


def cosine_beta_schedule(n_steps: int) -> th.Tensor:
    """Betas whose alpha-bar follows a squared cosine (Improved DDPM), as diffusers' ``squaredcos_cap_v2``."""

    def alpha_bar(step: float) -> float:
        return math.cos((step / n_steps + COSINE_OFFSET) / (1 + COSINE_OFFSET) * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar(i + 1) / alpha_bar(i), MAX_BETA) for i in range(n_steps)]
    return th.tensor(betas, dtype=th.float64)


def vp_beta_schedule(n_steps: int) -> th.Tensor:
    """Betas of the discretised variance-preserving SDE; Diffusion-QL's default, sound even for T=5."""
    t = th.arange(1, n_steps + 1, dtype=th.float64)
    alpha = th.exp(-VP_BETA_MIN / n_steps - 0.5 * (VP_BETA_MAX - VP_BETA_MIN) * (2 * t - 1) / n_steps**2)
    return 1 - alpha


BETA_SCHEDULES = {"linear": linear_beta_schedule, "cosine": cosine_beta_schedule, "vp": vp_beta_schedule}


def reaches_noise(n_diffusion_steps: int, beta_schedule: BetaScheduleName) -> bool:
    """Whether ``beta_schedule`` with T steps noises an action to alpha-bar_T <= ``MAX_TERMINAL_ALPHA_CUMPROD``."""
    terminal_alpha_cumprod = th.prod(1 - BETA_SCHEDULES[beta_schedule](n_diffusion_steps))
    return bool(terminal_alpha_cumprod <= MAX_TERMINAL_ALPHA_CUMPROD)


class DiffusionSchedule(nn.Module):
    """
    The constants of a discrete DDPM chain and the operations built on them.

    Every table is indexed by the diffusion step ``t`` in ``0..T``: step 0 is the clean action
    (alpha-bar = 1), so the consistent critic can be evaluated at t = 0 with the same tables.
    All operations take a per-sample tensor of steps, so one batch can mix steps.
    Tables are buffers: they move with ``.to(device)`` and are saved with the policy.

    :param n_diffusion_steps: number of noising steps T (1 to 1000)
    :param beta_schedule: "linear" (DDPM), "cosine" (Improved DDPM) or "vp" (Diffusion-QL)
    :param clip_denoised: clip the predicted clean action to [-1, 1], the action box, in each reverse step
    """

    def __init__(self, n_diffusion_steps: int, beta_schedule: BetaScheduleName = "vp", clip_denoised: bool = True):
        super().__init__()
        if not 1 <= n_diffusion_steps <= MAX_DIFFUSION_STEPS:
            raise ValueError(f"n_diffusion_steps must be between 1 and {MAX_DIFFUSION_STEPS}, got {n_diffusion_steps}")
        if beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"Unknown beta_schedule {beta_schedule!r}: choose one of {sorted(BETA_SCHEDULES)}")
        self.n_diffusion_steps = n_diffusion_steps
        self.beta_schedule = beta_schedule
        self.clip_denoised = clip_denoised

        betas = th.cat([th.zeros(1, dtype=th.float64), BETA_SCHEDULES[beta_schedule](n_diffusion_steps)])
        alphas = 1 - betas
        alphas_cumprod = th.cumprod(alphas, dim=0)
        if not reaches_noise(n_diffusion_steps, beta_schedule):
            raise ValueError(
                f"The {beta_schedule!r} schedule with n_diffusion_steps={n_diffusion_steps} does not reach noise: it "
                f"keeps alpha-bar_T = {alphas_cumprod[-1].item():.2f} of the action's signal at step T, so sampling, "
                "which starts from N(0, I), starts where the denoiser was never trained (DDPM's linear betas are "
                "meant for T of about 1000). Fix: beta_schedule='vp' (Diffusion-QL's, made for short chains) or "
                "'cosine', or more diffusion steps."
            )
        alphas_cumprod_prev = th.cat([th.ones(1, dtype=th.float64), alphas_cumprod[:-1]])
        # q(x_{t-1} | x_t, x_0) = N(coef_start * x_0 + coef_current * x_t, posterior_variance); zero at t = 1.
        posterior_variance = betas * (1 - alphas_cumprod_prev) / (1 - alphas_cumprod).clamp(min=1e-20)
        tables = {
            "betas": betas,
            "alphas_cumprod": alphas_cumprod,
            "sqrt_alphas_cumprod": alphas_cumprod.sqrt(),
            "sqrt_one_minus_alphas_cumprod": (1 - alphas_cumprod).sqrt(),
            "sqrt_recip_alphas_cumprod": (1 / alphas_cumprod).sqrt(),
            "sqrt_recipm1_alphas_cumprod": (1 / alphas_cumprod - 1).sqrt(),
            "posterior_std": posterior_variance.sqrt(),
            "posterior_coef_start": betas * alphas_cumprod_prev.sqrt() / (1 - alphas_cumprod).clamp(min=1e-20),
            "posterior_coef_current": (1 - alphas_cumprod_prev) * alphas.sqrt() / (1 - alphas_cumprod).clamp(min=1e-20),
            # Noise level of x_t / sqrt(alpha-bar_t) = x_0 + sigma_t * eps: the consistency-model time variable.
            "noise_levels": (1 / alphas_cumprod - 1).sqrt(),
        }
        for name, table in tables.items():
            self.register_buffer(name, table.float(), persistent=False)

    @staticmethod
    def _gather(table: th.Tensor, t: th.Tensor, like: th.Tensor) -> th.Tensor:
        """``table[t]`` shaped to broadcast against ``like`` (batch first)."""
        return table[t].reshape(-1, *([1] * (like.dim() - 1)))

    def sample_timesteps(self, batch_size: int, generator: th.Generator | None = None) -> th.Tensor:
        """Noisy steps t ~ Uniform{1, ..., T} (Eq. 4)."""
        return th.randint(1, self.n_diffusion_steps + 1, (batch_size,), device=self.betas.device, generator=generator)

    def q_sample(self, clean: th.Tensor, t: th.Tensor, noise: th.Tensor) -> th.Tensor:
        """Forward noising x_t = sqrt(alpha-bar_t) x_0 + sqrt(1 - alpha-bar_t) eps; t = 0 returns x_0."""
        return self._gather(self.sqrt_alphas_cumprod, t, clean) * clean + self._gather(
            self.sqrt_one_minus_alphas_cumprod, t, clean
        ) * noise

    def predict_start_from_noise(self, noisy: th.Tensor, t: th.Tensor, predicted_noise: th.Tensor) -> th.Tensor:
        """The clean action ``predicted_noise`` implies: x_0 = (x_t - sqrt(1 - alpha-bar_t) eps) / sqrt(alpha-bar_t)."""
        start = self._gather(self.sqrt_recip_alphas_cumprod, t, noisy) * noisy - self._gather(
            self.sqrt_recipm1_alphas_cumprod, t, noisy
        ) * predicted_noise
        return start.clamp(-1.0, 1.0) if self.clip_denoised else start

    def reverse_step(self, noisy: th.Tensor, t: th.Tensor, predicted_noise: th.Tensor, noise: th.Tensor) -> th.Tensor:
        """
        One DDPM reverse step x_t -> x_{t-1} ~ p(x_{t-1} | x_t) given the network's noise prediction.

        It is a differentiable function of ``predicted_noise``: Diffusion-QL back-propagates through it,
        CoQL calls it on a detached prediction.
        """
        start = self.predict_start_from_noise(noisy, t, predicted_noise)
        mean = self._gather(self.posterior_coef_start, t, noisy) * start + self._gather(
            self.posterior_coef_current, t, noisy
        ) * noisy
        return mean + self._gather(self.posterior_std, t, noisy) * noise

    def validate_inference_steps(self, n_inference_steps: int) -> None:
        """Raise a ValueError naming the problem when ``n_inference_steps`` is not a number of steps this chain has."""
        if not 1 <= n_inference_steps <= self.n_diffusion_steps:
            raise ValueError(
                f"n_inference_steps must be between 1 and n_diffusion_steps={self.n_diffusion_steps}, got "
                f"{n_inference_steps}: sampling can skip steps of the trained chain (DDIM), not add steps to it."
            )

    def sampling_steps(self, n_inference_steps: int | None = None) -> list[tuple[int, int]]:
        """
        The (t, next t) pairs a sampler of ``n_inference_steps`` denoiser calls goes through, from T down to 0:
        every step of the DDPM chain for None or T, the evenly strided steps of :func:`ddim_timesteps` for fewer.
        """
        if n_inference_steps is None or n_inference_steps == self.n_diffusion_steps:
            steps = list(range(self.n_diffusion_steps, 0, -1))
        else:
            self.validate_inference_steps(n_inference_steps)
            steps = ddim_timesteps(self.n_diffusion_steps, n_inference_steps)
        return list(zip(steps, [*steps[1:], 0], strict=True))

    def sample(
        self,
        denoiser: "NoisePredictionNetwork",
        features: th.Tensor,
        action_dim: int,
        generator: th.Generator | None = None,
        n_inference_steps: int | None = None,
        guidance: Guidance | None = None,
    ) -> th.Tensor:
        """
        Sample one action per row of ``features``, starting from x_T ~ N(0, I).

        With ``n_inference_steps`` None or T this is the whole DDPM reverse chain (T denoiser calls); with
        fewer, it is DDIM over that many evenly strided steps (:meth:`denoise`). Gradients flow
        through it when grad mode is on (Diffusion-QL needs that).

        :param guidance: ``guidance(a_t, t)``, the gradient of a log-density to add to the score at every step
            (classifier guidance, see :meth:`denoise`); None samples the policy itself
        """
        action = th.randn(features.shape[0], action_dim, device=features.device, generator=generator)
        steps = self.sampling_steps(n_inference_steps)
        return self.denoise(denoiser, features, action, steps, self.is_ddim(n_inference_steps), generator, guidance)

    def is_ddim(self, n_inference_steps: int | None) -> bool:
        """Whether a sampler of ``n_inference_steps`` denoiser calls skips steps of the chain (DDIM) or not (DDPM)."""
        return n_inference_steps is not None and n_inference_steps != self.n_diffusion_steps

    def denoise(
        self,
        denoiser: "NoisePredictionNetwork",
        features: th.Tensor,
        action: th.Tensor,
        steps: list[tuple[int, int]],
        ddim: bool,
        generator: th.Generator | None = None,
        guidance: Guidance | None = None,
    ) -> th.Tensor:
        """
        Run ``action`` (noisy at the first step of ``steps``) through ``steps`` of :meth:`sampling_steps`.

        Without ``ddim`` each step is a DDPM reverse step (:meth:`reverse_step`, fresh noise); with it, each is
        deterministic DDIM (Song et al. 2021): predict x_0 (clipped to the action box when ``clip_denoised``),
        recover the noise that this x_0 implies and re-noise it to the next step,
        a_s = sqrt(alpha-bar_s) x_0 + sqrt(1 - alpha-bar_s) eps. That is the first-order DPM-Solver, the sampler EDP
        uses (15 steps) so that T can be long; it needs no retraining, only the trained chain's tables.

        With ``guidance`` g(a_t, t) = grad_a log w(a_t, t), the noise prediction becomes
        eps - sqrt(1 - alpha-bar_t) g (Dhariwal & Nichol 2021): the score of p(a_t) w(a_t, t), so the chain samples
        (approximately) pi(a | s) w(a) with one weight in the same units at every t.
        """
        for current, following in steps:
            t = th.full((action.shape[0],), current, device=features.device, dtype=th.long)
            predicted_noise = denoiser(action, t, features)
            if guidance is not None:
                predicted_noise = predicted_noise - self._gather(
                    self.sqrt_one_minus_alphas_cumprod, t, action
                ) * guidance(action, t)
            if not ddim:
                noise = th.randn(action.shape, device=features.device, generator=generator)
                action = self.reverse_step(action, t, predicted_noise, noise)
            else:
                start = self.predict_start_from_noise(action, t, predicted_noise)
                noise = (action - self._gather(self.sqrt_alphas_cumprod, t, action) * start) / self._gather(
                    self.sqrt_one_minus_alphas_cumprod, t, action
                )
                action = self.q_sample(start, th.full_like(t, following), noise)
        return action


def ddim_timesteps(n_diffusion_steps: int, n_inference_steps: int) -> list[int]:
    """``n_inference_steps`` distinct steps spread evenly from T down to 1 (distinct because n_inference_steps <= T)."""
    return th.linspace(n_diffusion_steps, 1, n_inference_steps).round().long().tolist()


class SinusoidalTimeEmbedding(nn.Module):
    """Transformer-style sinusoidal embedding of the diffusion step, as in DDPM and Diffusion-QL."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        frequencies = th.exp(-math.log(10_000) * th.arange(half, dtype=th.float32) / max(half - 1, 1))
        self.register_buffer("frequencies", frequencies, persistent=False)

    def forward(self, t: th.Tensor) -> th.Tensor:
        angles = t.float().unsqueeze(-1) * self.frequencies
        return th.cat([angles.sin(), angles.cos()], dim=-1)


def create_time_embedding(time_embedding_dim: int, activation_fn: type[nn.Module]) -> nn.Sequential:
    """Sinusoidal features followed by a small MLP (Diffusion-QL's time encoder)."""
    return nn.Sequential(
        SinusoidalTimeEmbedding(time_embedding_dim),
        nn.Linear(time_embedding_dim, 2 * time_embedding_dim),
        activation_fn(),
        nn.Linear(2 * time_embedding_dim, time_embedding_dim),
    )


class NoisePredictionNetwork(nn.Module):
    """
    eps_theta(x_t, t, s): predicts the noise in a noisy action given the step and the observation features.

    :param action_dim: size of the (flattened) action, or of the action chunk
    :param features_dim: size of the observation features
    :param net_arch: hidden layer sizes of Diffusion-QL's MLP, or a mapping naming another denoiser body, e.g.
        ``dict(type="ln_resnet")`` (IDQL's LN-ResNet, ``sb3_coql.common.torch_layers.build_denoiser``), which then
        brings its own time embedding: ``time_embedding_dim`` and ``activation_fn`` are the MLP's only
    :param time_embedding_dim: size of the diffusion-step embedding
    :param activation_fn: activation (Mish, as in Diffusion-QL)
    """

    def __init__(
        self,
        action_dim: int,
        features_dim: int,
        net_arch: list[int] | Mapping[str, Any],
        time_embedding_dim: int = 16,
        activation_fn: type[nn.Module] = nn.Mish,
    ):
        super().__init__()
        self.action_dim = action_dim
        if isinstance(net_arch, Mapping):
            self.time_embedding, self.net = build_denoiser(net_arch, action_dim, features_dim)
            return
        self.time_embedding = create_time_embedding(time_embedding_dim, activation_fn)
        self.net = nn.Sequential(
            *create_mlp(action_dim + time_embedding_dim + features_dim, action_dim, net_arch, activation_fn)
        )

    def forward(self, noisy_action: th.Tensor, t: th.Tensor, features: th.Tensor) -> th.Tensor:
        return self.net(th.cat([noisy_action, self.time_embedding(t), features], dim=-1))
