"""Consistent Q-Learning (CoQL): an IQL critic, a consistent critic distilled from it, and a diffusion
policy trained with an advantage-weighted denoising loss that never back-propagates through the chain."""

from typing import Any, ClassVar, Literal

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_coql.common.diffusion import BetaScheduleName
from sb3_coql.common.iql_critic import train_iql_critic
from sb3_coql.common.losses import advantage_weights, denoising_loss
from sb3_coql.common.offline_algorithm import OfflineAlgorithm, OfflineDataRatio, RewardNormalization, WarmupActions
from sb3_coql.common.type_aliases import TrainingBatch
from sb3_coql.common.utils import gradient_step
from sb3_coql.coql.policies import CoQLPolicy, MlpPolicy
from sb3_coql.datasets.offline_data import DatasetSource

WeightedAction = Literal["reverse_step", "forward"]
WEIGHTED_ACTIONS = ("reverse_step", "forward")


def consistency_loss(consistent_q: th.Tensor, target_consistent_q: th.Tensor) -> th.Tensor:
    """L(phi) = d(Q~_phi(s, a_{t_n}, t_n), Q~_phi-(s, a_{t_{n-1}}, t_{n-1})), d the squared l2 distance  (Eq. 10)."""
    return th.nn.functional.mse_loss(consistent_q, target_consistent_q)


class CoQL(OfflineAlgorithm):
    """
    Consistent Q-Learning (CoQL)

    Paper: "Consistent Q-Learning" (CS 8803 DLM project milestone), Sections 3-4. The critic is IQL
    (Kostrikov et al. 2022, https://arxiv.org/abs/2110.06169): twin Q with a Polyak target and an
    expectile value V (Eq. 5-7). A consistent critic Q~(s, a_t, t) = c_skip(t) Q(s, a_t) + c_out(t) F(s, a_t, t)
    (Eq. 9) is distilled from Q with consistency training along the forward noising path (Eq. 10), so it
    scores the noisy actions of any diffusion step. The DDPM policy minimises the advantage-weighted
    denoising loss exp(alpha (Q~(s, a_{t-1}, t-1) - V(s))) ||eps - eps_theta(a_t, t, s)||^2 (Eq. 11), where
    a_{t-1} comes from one reverse step of the current policy: one update costs the same for any T.
    ``predict`` samples ``n_action_samples`` actions and picks one by a softmax over Q (Section 4.4).

    Defaults: IQL's critic settings (expectile 0.7, temperature 3, weight clip 100, lr 3e-4, batch 256,
    tau 0.005, [256, 256] critics) and Diffusion-QL's policy settings (T = 5, VP schedule, Mish MLP
    [256, 256, 256], 50 candidate actions at inference).

    :param policy: The policy model to use (MlpPolicy)
    :param env: The environment for spaces and evaluation (if registered in Gym, can be str);
        None when the dataset is a Minari dataset that can recover its environment
    :param dataset: A Minari dataset id, a ``minari.MinariDataset``, a D4RL-style ``.hdf5`` / ``.npz`` path,
        or a dict of arrays (observations, actions, rewards, terminals, timeouts, optional next_observations)
    :param learning_rate: learning rate for Adam, the same for every network;
        it can be a function of the current progress remaining (from 1 to 0)
    :param batch_size: Minibatch size for each gradient update
    :param tau: the soft update coefficient of the target critic ("Polyak update", between 0 and 1)
    :param gamma: the discount factor
    :param buffer_size: online fine-tuning (``learn(online=True)``) only: size of the online replay buffer
    :param learning_starts: online only: env steps collected before the first gradient step (SAC's meaning); what
        acts during them is ``warmup_actions``
    :param train_freq: online only: update every ``train_freq`` env steps, or ``(n, "episode")``
    :param gradient_steps: online only: gradient steps after each rollout (-1: as many as env steps)
    :param offline_data_ratio: share of each batch drawn from the offline dataset once online data exists
        (0.5: RLPD's symmetric sampling; None: uniform over offline and online data, as IQL's fine-tuning), or a
        schedule of it (e.g. SB3's ``LinearSchedule``) called with the online buffer's free capacity
        ``1 - n_online / buffer_size`` (see :class:`~sb3_coql.common.offline_algorithm.OfflineAlgorithm`)
    :param warmup_actions: online only: what acts during the first ``learning_starts`` env steps: ``"policy"`` (default,
        the offline policy's stochastic selection) or ``"random"`` (SB3's uniform actions); the base class says why
    :param online_actor_learning_rate: online only: the actor's constant learning rate while fine-tuning (None: its
        offline schedule, restarted; 0.0 freezes it, so the critics' fine-tuning acts through the selection alone)
    :param expectile: the expectile tau of V's asymmetric loss (Eq. 5-6); 0.5 is SARSA, towards 1 is max-Q
    :param temperature: alpha, the inverse temperature of the advantage weights (Eq. 11)
    :param max_weight: clip of the advantage weights, for stability (IQL uses 100)
    :param n_diffusion_steps: number of diffusion steps T
    :param beta_schedule: noise schedule: "vp" (Diffusion-QL), "linear" (DDPM) or "cosine" (Improved DDPM)
    :param n_action_samples: N, the candidate actions sampled per observation by ``predict``
    :param selection_temperature: inverse temperature of the softmax over Q that picks among the candidates
    :param standardize_selection: softmax over Q standardised over the N candidates of each observation,
        (Q - mean) / (std + eps), instead of raw Q: scale-free, the same ``selection_temperature`` gives the same
        sharpness for every reward scale (``reward_scale``, ``normalize_returns``, the dataset's units), as it is
        invariant to any positive affine transform of Q (see :class:`~sb3_coql.common.policies.DiffusionPolicy`)
    :param use_consistent_critic: train the consistent critic and weight with Q~; ``False`` is the paper's
        "No Consistent Critic" ablation, which weights with Q(s, a_{t-1}) instead
    :param weighted_action: the a_{t-1} that Eq. 11's weight scores. "reverse_step" (the paper): one reverse step
        of the current policy from a_t. It depends on the data's action only through a_t, so the weight is
        independent of eps given (s, a_t) and the weighted regression's minimiser stays E[eps | s, a_t], behaviour
        cloning's: the weights move the network's capacity, not its optimum. "forward" (beyond the paper): the
        data's action noised to t - 1 with a_t's noise, the pair the consistent critic trains on (Eq. 10), so the
        weight depends on the data's action (at t = 1 it is IQL's exp(alpha (Q(s, a_0) - V(s)))) and the
        minimiser is the advantage-weighted policy's
    :param consistency_tau: EMA rate of the consistency target network of Eq. 10
    :param max_grad_norm: clip the policy's gradient norm to this value (None: no clipping)
    :param actor_lr_decay: multiply the actor's learning rate by a cosine decay from 1 to 0 (IQL's, IDQL's and
        DiffusionBC's default); off by default, as the paper names no schedule for CoQL
    :param actor_lr_decay_steps: the gradient steps (``num_timesteps``, over every ``learn`` call) after which
        the decayed learning rate reaches 0; usually the run's total gradient steps
    :param chunk_size: H, the number of consecutive actions the policy denoises and the critics score as one
        chunk (Section 4.3); the critic learns from H-step windows with the H-step backup of Eq. 12. 1 is
        single actions
    :param n_action_steps: k <= H, how many actions of each chosen chunk ``predict`` executes, one per call,
        before it replans (default: H); pass ``predict`` its returned ``state`` and ``episode_start``
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model)
    :param reward_scale: every reward becomes ``reward_scale * r + reward_bias`` for training
    :param reward_bias: see ``reward_scale``
    :param normalize_returns: scale rewards by 1000 / (max - min episode return), as IQL on locomotion
    :param reward_normalization: normalise the dataset's rewards before ``reward_scale`` and ``reward_bias``:
        "standardize" ((r - mean) / std, Diffusion-QL's ``reward_tune='normalize'`` on pen), "min_max" (onto
        [-1, 1], EDP's Kitchen and Adroit) or None (rewards as they are)
    :param policy_kwargs: additional arguments to be passed to the policy on creation (network sizes...)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: CoQLPolicy

    def __init__(
        self,
        policy: str | type[CoQLPolicy],
        env: GymEnv | str | None,
        dataset: DatasetSource | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        buffer_size: int = 1_000_000,
        learning_starts: int = 0,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        offline_data_ratio: OfflineDataRatio = 0.5,
        warmup_actions: WarmupActions = "policy",
        online_actor_learning_rate: float | None = None,
        expectile: float = 0.7,
        temperature: float = 3.0,
        max_weight: float = 100.0,
        n_diffusion_steps: int = 5,
        beta_schedule: BetaScheduleName = "vp",
        n_action_samples: int = 50,
        selection_temperature: float = 1.0,
        standardize_selection: bool = False,
        use_consistent_critic: bool = True,
        weighted_action: WeightedAction = "reverse_step",
        consistency_tau: float = 0.005,
        max_grad_norm: float | None = None,
        actor_lr_decay: bool = False,
        actor_lr_decay_steps: int = 1_000_000,
        chunk_size: int = 1,
        n_action_steps: int | None = None,
        normalize_observations: bool = True,
        reward_scale: float = 1.0,
        reward_bias: float = 0.0,
        normalize_returns: bool = False,
        reward_normalization: RewardNormalization | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        super().__init__(
            policy,
            env,
            dataset=dataset,
            learning_rate=learning_rate,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            offline_data_ratio=offline_data_ratio,
            warmup_actions=warmup_actions,
            online_actor_learning_rate=online_actor_learning_rate,
            normalize_observations=normalize_observations,
            reward_scale=reward_scale,
            reward_bias=reward_bias,
            normalize_returns=normalize_returns,
            reward_normalization=reward_normalization,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.expectile = expectile
        self.temperature = temperature
        self.max_weight = max_weight
        self.n_diffusion_steps = n_diffusion_steps
        self.beta_schedule = beta_schedule
        self.n_action_samples = n_action_samples
        self.selection_temperature = selection_temperature
        self.standardize_selection = standardize_selection
        if weighted_action not in WEIGHTED_ACTIONS:
            raise ValueError(f"Unknown weighted_action {weighted_action!r}: choose one of {list(WEIGHTED_ACTIONS)}")
        self.use_consistent_critic = use_consistent_critic
        self.weighted_action = weighted_action
        self.consistency_tau = consistency_tau
        self.max_grad_norm = max_grad_norm
        self._set_actor_lr_decay(actor_lr_decay, actor_lr_decay_steps)
        self._set_chunking(chunk_size, n_action_steps)
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        self.policy_kwargs.update(
            n_diffusion_steps=self.n_diffusion_steps,
            beta_schedule=self.beta_schedule,
            n_action_samples=self.n_action_samples,
            selection_temperature=self.selection_temperature,
            standardize_selection=self.standardize_selection,
            use_consistent_critic=self.use_consistent_critic,
            **self._chunking_policy_kwargs(),
        )
        super()._setup_model()

    def _create_aliases(self) -> None:
        super()._create_aliases()
        if self.use_consistent_critic:
            self.consistent_critic = self.policy.consistent_critic
            self.consistent_critic_target = self.policy.consistent_critic_target

    def _optimizer_names(self) -> list[str]:
        names = super()._optimizer_names()
        return [*names, "consistent_critic.optimizer"] if self.use_consistent_critic else names

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "consistent_critic", "consistent_critic_target"]

    def _train_step(self, batch: TrainingBatch) -> dict[str, float]:
        """IQL's V and Q (Eq. 6-7), the consistent critic distilled from Q (Eq. 10), the weighted policy (Eq. 11)."""
        losses = train_iql_critic(self.policy, batch, self.expectile, self.tau)
        if self.use_consistent_critic:
            losses["consistency_loss"] = self._train_consistent_critic(batch)
        losses.update(self._train_actor(batch))
        return losses

    def _train_consistent_critic(self, batch: TrainingBatch) -> float:
        """
        Consistency training along the forward noising path: a_t and a_{t-1} share the same noise, so both
        lie on one trajectory of the probability flow, and Q~ at t is pulled towards the EMA target at t-1.
        At t-1 = 0 the target is Q(s, a_0) itself (c_skip(0) = 1), which anchors the chain to the critic.
        """
        schedule, features, actions = self.policy.schedule, batch.features, batch.actions
        t = schedule.sample_timesteps(actions.shape[0], self.train_generator)
        noise = self._sample_noise(actions.shape)
        noisy = schedule.q_sample(actions, t, noise)
        less_noisy = schedule.q_sample(actions, t - 1, noise)
        with th.no_grad():
            target = self.policy.consistent_q_value(features, less_noisy, t - 1, target=True)
        loss = consistency_loss(self.policy.consistent_q_value(features, noisy, t), target)  # Eq. 10
        gradient_step(self.consistent_critic.optimizer, loss)
        polyak_update(
            self.consistent_critic.parameters(), self.consistent_critic_target.parameters(), self.consistency_tau
        )
        return loss.item()

    def denoising_weights(
        self,
        features: th.Tensor,
        t: th.Tensor,
        noisy: th.Tensor,
        predicted_noise: th.Tensor,
        noise: th.Tensor,
        actions: th.Tensor | None = None,
        training_noise: th.Tensor | None = None,
    ) -> th.Tensor:
        """
        Eq. 11's weights exp(alpha (Q~(s, a_{t-1}, t-1) - V(s))), clipped at ``max_weight``; no gradient reaches any
        network. a_{t-1} (``weighted_action``): one reverse step of ``noisy`` on the detached ``predicted_noise`` and
        ``noise``, or ``actions`` noised to t - 1 with ``training_noise``, the noise that made ``noisy``.
        """
        with th.no_grad():
            if self.weighted_action == "forward":
                if actions is None or training_noise is None:
                    raise ValueError(
                        'weighted_action="forward" weighs the data actions: pass actions and training_noise'
                    )
                less_noisy = self.policy.schedule.q_sample(actions, t - 1, training_noise)
            else:
                less_noisy = self.policy.schedule.reverse_step(noisy, t, predicted_noise.detach(), noise)
            return advantage_weights(
                self.policy.consistent_q_value(features, less_noisy, t - 1),
                self.value_net(features),
                self.temperature,
                self.max_weight,
            )

    def _train_actor(self, batch: TrainingBatch) -> dict[str, float]:
        """Eq. 11: one denoiser evaluation, one reverse step on its detached output, no gradient through the chain."""
        features = batch.features
        t, noise, noisy, predicted_noise = self.policy.noised_prediction(features, batch.actions, self.train_generator)
        weights = self.denoising_weights(
            features, t, noisy, predicted_noise, self._sample_noise(noisy.shape), batch.actions, noise
        )
        loss = denoising_loss(noise, predicted_noise, weights)  # Eq. 11
        gradient_step(self.actor.optimizer, loss, self.max_grad_norm)
        return {"actor_loss": loss.item(), "mean_advantage_weight": weights.mean().item()}
