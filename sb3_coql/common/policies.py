"""The policies every algorithm of the package builds on: the observation normaliser and IQL critics shared
by all (OfflinePolicy), and the DDPM actor with energy-based action selection (DiffusionPolicy)."""

import inspect
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim, get_flattened_obs_dim
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_coql.common.chunking import (
    ChunkState,
    copy_chunk_state,
    most_coherent_candidates,
    pop_next_actions,
    resolve_n_action_steps,
)
from sb3_coql.common.critics import EnsembleCritic, ValueNetwork, twin_q_min
from sb3_coql.common.diffusion import BetaScheduleName, DiffusionSchedule, NoisePredictionNetwork
from sb3_coql.common.selection import densest_candidates, select_by_energy
from sb3_coql.common.type_aliases import NoisedPrediction

# Keeps the normaliser finite for observation dimensions that never change in the dataset.
MIN_OBSERVATION_STD = 1e-3


class OfflinePolicy(BasePolicy):
    """
    Base of every policy of the package: the observation normaliser, the optional IQL critics (twin Q
    with a target copy, and V), and the seeded generator that ``predict`` samples with.

    Actions are in [-1, 1] inside the policy (``squash_output=True``): ``predict`` rescales them to the
    action space. Observations are normalised with the dataset's mean and std, kept as buffers so that a
    saved model predicts without its dataset. Subclasses build the actor in ``_build``.

    :param observation_space: Observation space
    :param action_space: Action space (a Box)
    :param lr_schedule: Learning rate schedule (could be constant)
    :param critic_net_arch: hidden layers of the Q and V networks (IQL uses [256, 256])
    :param critic_activation_fn: activation of the critics (ReLU, as IQL)
    :param n_critics: number of Q networks (clipped double-Q)
    :param use_critic: whether to build the Q networks (behaviour cloning needs none)
    :param use_value_function: whether to build the IQL state-value network V(s)
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` by default
    :param optimizer_kwargs: Additional keyword arguments, excluding the learning rate, to pass to the optimizer
    """

    # H, the actions the networks see at once: ``action_dim`` is the flat chunk size H * env_action_dim, so
    # the critics score whole chunks (Eq. 12). Policies that act one step at a time keep 1.
    chunk_size: int = 1

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        critic_net_arch: list[int] | None = None,
        critic_activation_fn: type[nn.Module] = nn.ReLU,
        n_critics: int = 2,
        use_critic: bool = True,
        use_value_function: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=False,
        )
        self.critic_net_arch = critic_net_arch if critic_net_arch is not None else [256, 256]
        self.critic_activation_fn = critic_activation_fn
        self.n_critics = n_critics
        self.use_critic = use_critic
        self.use_value_function = use_value_function
        self.features_dim = get_flattened_obs_dim(observation_space)
        self.env_action_dim = get_action_dim(action_space)
        self.action_dim = self.chunk_size * self.env_action_dim
        self._sampling_generator: th.Generator | None = None
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        self.register_buffer("observation_mean", th.zeros(self.features_dim))
        self.register_buffer("observation_std", th.ones(self.features_dim))
        if self.use_critic:
            self.critic = EnsembleCritic(
                self.features_dim, self.action_dim, self.critic_net_arch, self.critic_activation_fn, self.n_critics
            )
            self.critic.optimizer = self.make_optimizer(self.critic, lr_schedule)
            self.critic_target = EnsembleCritic(
                self.features_dim, self.action_dim, self.critic_net_arch, self.critic_activation_fn, self.n_critics
            )
            self.critic_target.load_state_dict(self.critic.state_dict())
            self.critic_target.set_training_mode(False)
        if self.use_value_function:
            self.value_net = ValueNetwork(self.features_dim, self.critic_net_arch, self.critic_activation_fn)
            self.value_net.optimizer = self.make_optimizer(self.value_net, lr_schedule)

    def make_optimizer(
        self,
        module: nn.Module,
        lr_schedule: Schedule,
        optimizer_class: type[th.optim.Optimizer] | None = None,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> th.optim.Optimizer:
        """
        ``optimizer_class`` over ``module``'s parameters. Optimizers that have a multi-tensor implementation
        (Adam, AdamW, ...) use it unless ``optimizer_kwargs`` chooses: PyTorch defaults to it on CUDA only, and
        on CPU too it is the same update in a few batched ops instead of a dozen per parameter tensor.

        :param module: the network to optimise
        :param lr_schedule: its learning rate schedule (the optimizer starts at ``lr_schedule(1)``)
        :param optimizer_class: the optimizer of this network (None: the policy's ``optimizer_class``)
        :param optimizer_kwargs: its arguments, excluding the learning rate (None: the policy's ``optimizer_kwargs``)
        """
        optimizer_class = self.optimizer_class if optimizer_class is None else optimizer_class
        kwargs = dict(self.optimizer_kwargs if optimizer_kwargs is None else optimizer_kwargs)
        if "foreach" in inspect.signature(optimizer_class).parameters and not {"foreach", "fused"} & set(kwargs):
            kwargs["foreach"] = True
        return optimizer_class(module.parameters(), lr=lr_schedule(1), **kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            critic_net_arch=self.critic_net_arch,
            critic_activation_fn=self.critic_activation_fn,
            n_critics=self.n_critics,
            use_critic=self.use_critic,
            use_value_function=self.use_value_function,
            lr_schedule=self._dummy_schedule,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data

    def set_observation_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Normalise observations with these statistics from now on (stored in the policy's state dict)."""
        self.observation_mean.copy_(th.as_tensor(mean, dtype=th.float32).reshape(-1))
        self.observation_std.copy_(th.as_tensor(std, dtype=th.float32).reshape(-1).clamp(min=MIN_OBSERVATION_STD))

    def observation_features(self, obs: PyTorchObs) -> th.Tensor:
        """Flat, normalised observation: the input of every network."""
        assert isinstance(obs, th.Tensor)
        return (obs.float().flatten(start_dim=1) - self.observation_mean) / self.observation_std

    def seed_sampling(self, seed: int | None) -> None:
        """Seed the generator used for sampling candidate actions and choosing among them."""
        self._sampling_generator = th.Generator(device=self.device)
        if seed is None:
            self._sampling_generator.seed()
        else:
            self._sampling_generator.manual_seed(seed)

    def sampling_generator(self) -> th.Generator:
        """The seeded generator ``predict`` samples with, on the policy's device (re-made, unseeded, after a move)."""
        if self._sampling_generator is None or self._sampling_generator.device != self.device:
            self.seed_sampling(None)
        assert self._sampling_generator is not None
        return self._sampling_generator

    def q_value(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The critic that scores actions: min of the twin target critics, as IQL acts on."""
        return twin_q_min(self.critic_target, features, actions)

    def set_training_mode(self, mode: bool) -> None:
        for module in self.children():
            module.train(mode)
        if self.use_critic:
            self.critic_target.set_training_mode(False)
        self.training = mode


def kept_count(fraction: float, n_candidates: int) -> int:
    """How many of ``n_candidates`` a ``*_keep_fraction`` keeps: the nearest whole number, at least one."""
    return max(1, round(fraction * n_candidates))


class DiffusionPolicy(OfflinePolicy):
    """
    Diffusion policy with energy-based action selection (Section 4.4): ``predict`` samples
    ``n_action_samples`` actions per observation in one batched pass and picks one by a softmax over Q
    (the arg-max when ``deterministic=True``). Without a critic it returns one sampled action, and with
    ``deterministic=True`` the policy's mode as ``n_action_samples`` samples estimate it: the sample where they are
    densest (:func:`~sb3_coql.common.selection.densest_candidates`).

    With ``chunk_size`` H > 1 (Section 4.3) the actor denoises whole chunks of H actions, flattened to
    H * env_action_dim, and the critics score the flat chunks. ``predict`` still returns one action per call:
    it executes the first ``n_action_steps`` actions of the chosen chunk, one per call, keeping the rest in
    the ``state`` it returns (as SB3's recurrent policies do; pass it back with ``episode_start``), and replans
    when they are spent or the env's episode starts.

    :param observation_space: Observation space
    :param action_space: Action space (a Box)
    :param lr_schedule: Learning rate schedule (could be constant)
    :param net_arch: hidden layers of the noise-prediction network (Diffusion-QL: [256, 256, 256])
    :param activation_fn: activation of the noise-prediction network (Mish, as Diffusion-QL)
    :param n_diffusion_steps: number of diffusion steps T
    :param beta_schedule: noise schedule: "vp", "linear" or "cosine"
    :param n_action_samples: number N of candidate actions sampled per observation at inference
    :param selection_temperature: inverse temperature of the softmax over Q in energy-based selection (over the
        standardised Q with ``standardize_selection``); it can be changed on a loaded model
        (``model.policy.selection_temperature = 3.0``)
    :param standardize_selection: take the softmax over Q standardised over the N candidates of each observation,
        z = (Q - mean Q) / (std Q + eps), instead of over raw Q. A softmax over raw Q depends on the scale of the
        rewards (``reward_scale``, ``normalize_returns``, the dataset's units): one temperature is nearly the arg-max
        on one dataset and nearly uniform on another. z is invariant to any positive affine transform of Q, so the
        same temperature means the same sharpness for every reward scale. Equal scores give a uniform choice. It
        can be changed on a loaded model (``model.policy.standardize_selection = True``); the arg-max
        (``deterministic=True``) does not depend on it. Off by default, from benchmarks/selection_scale.py
        (navigation/noisy-v1, CoQL at reward_scale 1, 10 and normalize_returns, IDQL, 4000 steps, 2 seeds, 20
        episodes): it keeps the same sharpness at every scale, but standardising each state divides away how much
        more the critic separates the candidates in one state than in another, and at reward_scale 1 it succeeded
        less than the raw softmax at T = 1 (0.36 against 0.70). For rewards not of unit order use it with
        ``selection_temperature=0.3``, its best measured temperature (0.59 against 0.03 at scale 10)
    :param time_embedding_dim: size of the diffusion-step embedding
    :param chunk_size: H, the number of consecutive actions denoised (and scored) as one chunk; 1 is single actions
    :param n_action_steps: k <= H, the actions of each chosen chunk executed before replanning (default: H)
    :param coherence_keep_fraction: with chunks and k < H, at every replan within an episode, keep only this share
        of the N candidate chunks, those whose first H - k actions are closest to the previous chunk's unexecuted
        ones, and select among them (backward coherence, Bidirectional Decoding, Liu et al. 2024). It keeps the mode
        being executed where the critic cannot tell modes apart, so that the arg-max does not switch between them
        at every replan (README, "Mode switching between replans"). A policy without a critic (DiffusionBC, as in
        the Bidirectional Decoding paper) samples ``n_action_samples`` chunks at such a replan and takes one of the
        kept ones uniformly. 1 (default) keeps every candidate, as before; it can be changed on a loaded model
        (``model.policy.coherence_keep_fraction = 0.25``)
    :param density_keep_fraction: keep only this share of the N candidates, those where the N samples are densest
        (a k-nearest-neighbour estimate, :func:`~sb3_coql.common.selection.densest_candidates`), and select among
        them. It drops the samples between the policy's modes, actions the data does not have (nav-opt's start,
        between its two paths), where a critic extrapolates and where a policy without a critic strays from both
        paths (README, "nav-opt in version 1 of the env"). With ``coherence_keep_fraction`` too, the coherent share
        is taken among the densest. A policy without a critic then samples N actions and takes one of the kept ones
        uniformly. 1 (default) keeps every candidate; it can be changed on a loaded model
        (``model.policy.density_keep_fraction = 0.5``). Off by default, from benchmarks/navigation_opt_failures.py
        (IDQL, 5 seeds): at 0.5 it removed every failure on nav-opt (0 of 1,000 episodes, softmax and arg-max,
        single and chunked), but on the noisy nav-slow-noisy the softmax among the densest half failed 216 of 250
        episodes where the plain softmax failed 19. The density ranks the most concentrated part of the policy's
        distribution first, whatever the critic says: nav-slow-noisy draws a speed per episode and an episode's
        actions spread with its speed, so the densest half is the slowest candidates, with half the lateral step at
        the start (benchmarks/navigation_density_filter.py). Use it where the data's good actions are its most
        concentrated ones
    :param n_inference_steps: denoiser calls per sampled action in ``predict``: None (default) is T, the whole
        DDPM chain; fewer than T samples by DDIM over that many evenly strided steps of the trained chain, without
        retraining. Saved with the model; it can be changed on a loaded model (``model.policy.n_inference_steps = 2``)
    :param use_actor_target: build ``actor_target``, an exponential moving average of the noise-prediction network
        (Diffusion-QL's and EDP's critic targets, IDQL's sampler; the algorithm updates it). It is part of the state
        dict, so it is saved and loaded with the model; it has no optimizer and always runs in evaluation mode
    :param kwargs: the critic and optimizer arguments of :class:`OfflinePolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.Mish,
        n_diffusion_steps: int = 5,
        beta_schedule: BetaScheduleName = "vp",
        n_action_samples: int = 50,
        selection_temperature: float = 1.0,
        standardize_selection: bool = False,
        time_embedding_dim: int = 16,
        chunk_size: int = 1,
        n_action_steps: int | None = None,
        coherence_keep_fraction: float = 1.0,
        density_keep_fraction: float = 1.0,
        n_inference_steps: int | None = None,
        use_actor_target: bool = False,
        **kwargs: Any,
    ):
        for name, fraction in (
            ("coherence_keep_fraction", coherence_keep_fraction),
            ("density_keep_fraction", density_keep_fraction),
        ):
            if not 0.0 < fraction <= 1.0:
                raise ValueError(f"{name} must lie in (0, 1] (1: keep every candidate), got {fraction}")
        self.coherence_keep_fraction = coherence_keep_fraction
        self.density_keep_fraction = density_keep_fraction
        self.use_actor_target = use_actor_target
        self.n_action_steps = resolve_n_action_steps(chunk_size, n_action_steps)
        self.chunk_size = chunk_size
        self.net_arch = net_arch if net_arch is not None else [256, 256, 256]
        self.activation_fn = activation_fn
        self.n_diffusion_steps = n_diffusion_steps
        self.beta_schedule = beta_schedule
        self.n_action_samples = n_action_samples
        self.selection_temperature = selection_temperature
        self.standardize_selection = standardize_selection
        self.time_embedding_dim = time_embedding_dim
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
        self.n_inference_steps = n_inference_steps  # type: ignore[assignment]  (None: resolved to T)

    @property
    def n_inference_steps(self) -> int:
        """Denoiser calls per sampled action in ``predict``: T samples the DDPM chain, fewer sample by DDIM."""
        return self._n_inference_steps

    @n_inference_steps.setter
    def n_inference_steps(self, n_inference_steps: int | None) -> None:
        if n_inference_steps is None:
            n_inference_steps = self.n_diffusion_steps
        self.schedule.validate_inference_steps(n_inference_steps)
        self._n_inference_steps = int(n_inference_steps)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        self.schedule = DiffusionSchedule(self.n_diffusion_steps, self.beta_schedule)
        self.actor = self._make_denoiser()
        self.actor.optimizer = self.make_optimizer(self.actor, lr_schedule)
        if self.use_actor_target:
            # A fresh network loaded with the actor's weights rather than a deepcopy, which would copy its optimizer.
            self.actor_target = self._make_denoiser()
            self.actor_target.load_state_dict(self.actor.state_dict())
            self.actor_target.requires_grad_(False)
            self.actor_target.train(False)

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        if self.use_actor_target:
            self.actor_target.train(False)

    def _make_denoiser(self) -> NoisePredictionNetwork:
        return NoisePredictionNetwork(
            self.action_dim, self.features_dim, self.net_arch, self.time_embedding_dim, self.activation_fn
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            n_diffusion_steps=self.n_diffusion_steps,
            beta_schedule=self.beta_schedule,
            n_action_samples=self.n_action_samples,
            selection_temperature=self.selection_temperature,
            standardize_selection=self.standardize_selection,
            time_embedding_dim=self.time_embedding_dim,
            chunk_size=self.chunk_size,
            n_action_steps=self.n_action_steps,
            coherence_keep_fraction=self.coherence_keep_fraction,
            density_keep_fraction=self.density_keep_fraction,
            n_inference_steps=self.n_inference_steps,
            use_actor_target=self.use_actor_target,
        )
        return data

    def sample_actions(self, features: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        """One action per row of ``features`` in :attr:`n_inference_steps` denoiser calls (DDPM for T, else DDIM)."""
        return self.schedule.sample(self.actor, features, self.action_dim, generator, self.n_inference_steps)

    def noised_prediction(
        self, features: th.Tensor, actions: th.Tensor, generator: th.Generator | None = None
    ) -> NoisedPrediction:
        """
        t ~ U{1..T}, eps ~ N(0, I), a_t = q_sample(a_0, t, eps) and one call of eps_theta(a_t, t, s), with gradients
        to the actor: the inputs of the denoising loss (Eq. 4) and of every loss built on it.

        :param actions: the clean actions a_0 (the dataset's), shape (batch, action_dim)
        :param generator: the training generator, so a seeded model repeats its updates
        """
        t = self.schedule.sample_timesteps(actions.shape[0], generator)
        noise = th.randn(actions.shape, device=actions.device, generator=generator)
        noisy_actions = self.schedule.q_sample(actions, t, noise)
        return NoisedPrediction(t, noise, noisy_actions, self.actor(noisy_actions, t, features))

    def candidate_scores(self, features: th.Tensor, candidates: th.Tensor) -> th.Tensor:
        """Q of every candidate (batch, N, action_dim) of its observation, shape (batch, N), in one pass."""
        batch_size, n_candidates = candidates.shape[:2]
        scores = self.q_value(features.repeat_interleave(n_candidates, dim=0), candidates.flatten(0, 1))
        return scores.reshape(batch_size, n_candidates)

    def select_action(
        self, features: th.Tensor, candidates: th.Tensor, deterministic: bool, generator: th.Generator
    ) -> th.Tensor:
        """
        Energy-based selection among ``candidates`` (batch, N, action_dim); subclasses may weigh differently. Without
        a critic (DiffusionBC) every candidate is a sample of the policy, so one is chosen uniformly, or with
        ``deterministic`` the densest, the samples' estimate of the policy's mode.
        """
        if not self.use_critic:
            if deterministic:
                return densest_candidates(candidates, n_keep=1)[:, 0]
            uniform = th.zeros(candidates.shape[:2], device=candidates.device)
            return select_by_energy(candidates, uniform, 0.0, False, generator)
        scores = self.candidate_scores(features, candidates)
        temperature, standardize = self.selection_temperature, self.standardize_selection
        return select_by_energy(candidates, scores, temperature, deterministic, generator, standardize=standardize)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """``n_action_samples`` candidates for every observation, sampled in one batched pass, then selection."""
        features = self.observation_features(observation)
        generator = self.sampling_generator()
        if not self.use_critic and not deterministic and self.density_keep_fraction >= 1.0:
            return self.sample_actions(features, generator)
        candidates = self.keep_densest(self.sample_candidates(features, generator))
        return self.select_action(features, candidates, deterministic, generator)

    def keep_densest(self, candidates: th.Tensor) -> th.Tensor:
        """The ``density_keep_fraction`` share of the candidates (batch, N, action_dim) where they are densest, at
        least one; all of them, unchanged, at 1."""
        if self.density_keep_fraction >= 1.0:
            return candidates
        return densest_candidates(candidates, kept_count(self.density_keep_fraction, candidates.shape[1]))

    def sample_candidates(self, features: th.Tensor, generator: th.Generator) -> th.Tensor:
        """``n_action_samples`` actions for every row of ``features``, shape (batch, N, action_dim), in one pass."""
        batch_size, n_candidates = features.shape[0], self.n_action_samples
        candidates = self.sample_actions(features.repeat_interleave(n_candidates, dim=0), generator)
        return candidates.reshape(batch_size, n_candidates, self.action_dim)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: ChunkState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, ChunkState | None]:
        """
        SB3's ``predict``; for chunks, one action per call from each env's queue, replanning the envs whose
        ``n_action_steps`` actions are spent or whose ``episode_start`` is True.

        :param observation: the input observation(s), batched for a VecEnv
        :param state: the ``state`` the previous call returned (None: every env plans a new chunk)
        :param episode_start: per env, whether its episode just started (clears its queue)
        :param deterministic: arg-max instead of the softmax over Q among the candidate chunks
        :return: the action(s) in the env's units, and the state to pass to the next call
        """
        if self.chunk_size == 1:
            return super().predict(observation, state, episode_start, deterministic)
        self.set_training_mode(False)
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        n_envs = obs_tensor.shape[0]
        queue, remaining = copy_chunk_state(state, n_envs, self.chunk_size, self.env_action_dim, episode_start)
        replan = np.flatnonzero(remaining <= 0)
        if len(replan) > 0:
            # The previous chunk's unexecuted actions (its last H - k) continue the same episode only when a state
            # was passed and the episode did not just start.
            continuing = np.full(n_envs, state is not None)
            if episode_start is not None:
                continuing &= ~np.asarray(episode_start, bool).reshape(-1)
            queue[replan] = self._plan_chunks(
                obs_tensor[th.as_tensor(replan, device=obs_tensor.device)],
                deterministic,
                tails=queue[replan, : self.chunk_size - self.n_action_steps],
                continuing=continuing[replan],
            )
            remaining[replan] = self.n_action_steps
        actions, next_state = pop_next_actions(queue, remaining)
        actions = self.unscale_action(actions.reshape((-1, *self.action_space.shape)))  # type: ignore[misc]
        return (actions if vectorized_env else actions.squeeze(axis=0)), next_state

    def _plan_chunks(
        self, observation: th.Tensor, deterministic: bool, tails: np.ndarray, continuing: np.ndarray
    ) -> np.ndarray:
        """
        The selected chunk of every observation, shape (batch, H, env_action_dim), in [-1, 1].

        :param tails: the previous chunk's unexecuted actions of every observation, (batch, H - k, env_action_dim)
        :param continuing: per observation, whether ``tails`` belong to its episode (``coherence_keep_fraction``)
        """
        with th.no_grad():
            coherent = self.coherence_keep_fraction < 1.0 and tails.shape[1] > 0
            if not coherent or not continuing.any():
                chunks = self._predict(observation, deterministic=deterministic)
            else:
                chunks = self._select_coherent(observation, deterministic, th.as_tensor(tails), continuing)
        return chunks.cpu().numpy().reshape(-1, self.chunk_size, self.env_action_dim)

    def _select_coherent(
        self, observation: th.Tensor, deterministic: bool, tails: th.Tensor, continuing: np.ndarray
    ) -> th.Tensor:
        """Selection among the most coherent candidates where an episode continues, among all of them elsewhere."""
        features = self.observation_features(observation)
        generator = self.sampling_generator()
        candidates = self.keep_densest(self.sample_candidates(features, generator))
        chosen = th.empty(candidates.shape[0], candidates.shape[2], device=candidates.device)
        rows = th.as_tensor(continuing, device=candidates.device)
        if not rows.all():
            chosen[~rows] = self.select_action(features[~rows], candidates[~rows], deterministic, generator)
        n_keep = kept_count(self.coherence_keep_fraction, candidates.shape[1])
        coherent = most_coherent_candidates(candidates[rows], tails.to(candidates.device)[rows], n_keep)
        chosen[rows] = self.select_action(features[rows], coherent, deterministic, generator)
        return chosen
