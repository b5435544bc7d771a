"""Diffusion-QL: a TD3-style twin critic and a diffusion policy trained with the denoising loss plus a
Q-maximisation term whose gradient flows through the whole reverse chain."""

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import FloatSchedule, polyak_update, update_learning_rate

from sb3_coql.common.critics import twin_q_min
from sb3_coql.common.diffusion import BetaScheduleName
from sb3_coql.common.losses import critic_loss, mean_denoising_loss
from sb3_coql.common.offline_algorithm import OfflineAlgorithm, OfflineDataRatio, RewardNormalization, WarmupActions
from sb3_coql.common.type_aliases import NoisedPrediction, TrainingBatch
from sb3_coql.common.utils import gradient_step
from sb3_coql.datasets.offline_data import DatasetSource
from sb3_coql.diffusion_ql.policies import DiffusionQLPolicy, MlpPolicy

# Next-state actions sampled per next state for the max-Q backup (agents/ql_diffusion.py:117-123, repeats=10).
MAX_Q_BACKUP_SAMPLES = 10
# Diffusion-QL's critic Adam has a fixed rate whatever the dataset's actor rate (agents/ql_diffusion.py:87,
# ``lr=3e-4``, where the actor's at :74 takes main.py's per-dataset ``lr``: 3e-5 on pen).
DIFFUSION_QL_CRITIC_LEARNING_RATE = 3e-4

def normalized_q_loss(q_value: th.Tensor, normalizing_q_value: th.Tensor) -> th.Tensor:
    """
    -E[Q(s, a)] / E[|Q(s, a)|], the normaliser without gradient (the Q term of Eq. 2).

    Diffusion-QL's code divides by the mean magnitude of a Q estimate so that eta does not depend on
    the scale of the rewards; the gradient is that of -Q scaled by a constant.
    """
    return -q_value.mean() / normalizing_q_value.abs().mean().detach()


def diffusion_ql_loss(bc_loss: th.Tensor, q_loss: th.Tensor, eta: float) -> th.Tensor:
    """L(theta) = L_D(theta) - eta E_{s ~ D, a ~ pi_theta(s)}[Q(s, a)]  (Eq. 2)."""
    return bc_loss + eta * q_loss


def max_q_backup(target_q_values: tuple[th.Tensor, ...], n_samples: int) -> th.Tensor:
    """
    min_i max_j Q_target_i(s', a'_j) over ``n_samples`` actions a'_j per next state.

    As Diffusion-QL's code: each critic takes its own max over the samples, then the twin minimum.

    :param target_q_values: each critic's values on the repeated next states, shape (batch * n_samples, 1)
    """
    per_critic = th.cat(target_q_values, dim=1).reshape(-1, n_samples, len(target_q_values))
    return per_critic.max(dim=1).values.min(dim=1, keepdim=True).values


class DiffusionQL(OfflineAlgorithm):
    """
    Diffusion Q-Learning (Diffusion-QL)

    Paper: "Diffusion Policies as an Expressive Policy Class for Offline Reinforcement Learning"
    (Wang et al. 2022), https://arxiv.org/abs/2208.06193;
    code: https://github.com/Zhendong-Wang/Diffusion-Policies-for-Offline-RL.
    The DDPM policy minimises L_D(theta) - eta E[Q(s, a)] (Eq. 2 of the CoQL paper) with a ~ pi_theta(s)
    drawn by the full reverse chain with gradients: one update runs the denoiser 1 + T times with
    back-propagation, and T more times without it for the critic's target. The critic is TD3's clipped
    double Q, y = r + gamma (1 - d) min_i Q_target_i(s', a'), with a' from the full chain of an EMA copy of
    the actor. ``predict`` samples ``n_action_samples`` actions and picks one by a softmax over Q.

    Defaults: Diffusion-QL's locomotion settings (agents/ql_diffusion.py and main.py): T = 5 with the VP
    schedule (main.py:197-198), eta = 1, actor lr 3e-4 and a critic lr fixed at 3e-4 whatever the actor's
    (ql_diffusion.py:74 and :87), batch 256, gamma 0.99, tau 0.005 (main.py:187-194), EMA decay 0.995 from update
    1000 every 5 updates (ql_diffusion.py:61-63), gradient-norm clip 1.0 (the agent's default, ql_diffusion.py:67;
    main.py tunes 1 to 10 per dataset: the zoo configs hold that table), Mish networks of [256, 256, 256]
    (agents/model.py:33-40, ql_diffusion.py:17-34), 50 candidate actions at inference, chosen by a softmax over the
    target critic's min Q (ql_diffusion.py:187-194). Raw observations (``normalize_observations=False``): the
    agent trains on ``d4rl.qlearning_dataset`` as it is (main.py:42, utils/data_sampler.py:13) and acts on the
    env's observations (main.py:160). A constant learning rate: the README's runs pass ``--lr_decay``, but the
    cosine scheduler steps once per 50-epoch ``train`` call against ``T_max`` = the number of epochs
    (ql_diffusion.py:89-91 and :181-183, main.py:84-88), so the rate ends at 99.9% of its start.

    :param policy: The policy model to use (MlpPolicy)
    :param env: The environment for spaces and evaluation (if registered in Gym, can be str);
        None when the dataset is a Minari dataset that can recover its environment
    :param dataset: A Minari dataset id, a ``minari.MinariDataset``, a D4RL-style ``.hdf5`` / ``.npz`` path,
        or a dict of arrays (observations, actions, rewards, terminals, timeouts, optional next_observations)
    :param learning_rate: learning rate for the actor's Adam (Diffusion-QL's per-dataset ``lr``); it can be a
        function of the current progress remaining (from 1 to 0)
    :param critic_learning_rate: learning rate for the critics' Adam (float or schedule); Diffusion-QL keeps it at
        3e-4 whatever the actor's. None: ``learning_rate``, one rate for every network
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
    :param eta: weight of the normalised Q-maximisation term against the denoising loss (Eq. 2)
    :param max_q_backup: bootstrap from the best of 10 EMA-policy actions per next state
        (Diffusion-QL's AntMaze setting)
    :param n_diffusion_steps: number of diffusion steps T; one update's cost grows linearly with it
    :param beta_schedule: noise schedule: "vp" (Diffusion-QL), "linear" (DDPM) or "cosine" (Improved DDPM)
    :param ema_decay: decay of the EMA actor that samples the critic's target actions
    :param step_start_ema: updates before the EMA starts; until then the EMA actor keeps its initial weights
    :param update_ema_every: the EMA actor is updated every this many updates
    :param max_grad_norm: clip the gradient norm of the actor and of the critic to this value (None: no clipping)
    :param n_action_samples: N, the candidate actions sampled per observation by ``predict``
    :param selection_temperature: inverse temperature of the softmax over Q that picks among the candidates
    :param standardize_selection: softmax over Q standardised over the N candidates of each observation,
        (Q - mean) / (std + eps), instead of raw Q: scale-free, the same ``selection_temperature`` gives the same
        sharpness for every reward scale (``reward_scale``, ``normalize_returns``, the dataset's units), as it is
        invariant to any positive affine transform of Q (see :class:`~sb3_coql.common.policies.DiffusionPolicy`)
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model);
        Diffusion-QL trains on raw observations
    :param reward_normalization: normalise the dataset's rewards before ``reward_scale`` and ``reward_bias``:
        "standardize" ((r - mean) / std, Diffusion-QL's ``reward_tune='normalize'`` on pen), "min_max" (onto
        [-1, 1], EDP's Kitchen and Adroit) or None (rewards as they are)
    :param reward_scale: every reward becomes ``reward_scale * r + reward_bias`` for training
    :param reward_bias: see ``reward_scale``
    :param normalize_returns: scale rewards by 1000 / (max - min episode return), as IQL on locomotion
    :param policy_kwargs: additional arguments to be passed to the policy on creation (network sizes...)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: DiffusionQLPolicy

    def __init__(
        self,
        policy: str | type[DiffusionQLPolicy],
        env: GymEnv | str | None,
        dataset: DatasetSource | None = None,
        learning_rate: float | Schedule = 3e-4,
        critic_learning_rate: float | Schedule | None = DIFFUSION_QL_CRITIC_LEARNING_RATE,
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
        eta: float = 1.0,
        max_q_backup: bool = False,
        n_diffusion_steps: int = 5,
        beta_schedule: BetaScheduleName = "vp",
        ema_decay: float = 0.995,
        step_start_ema: int = 1000,
        update_ema_every: int = 5,
        max_grad_norm: float | None = 1.0,
        n_action_samples: int = 50,
        selection_temperature: float = 1.0,
        standardize_selection: bool = False,
        normalize_observations: bool = False,
        reward_normalization: RewardNormalization | None = None,
        reward_scale: float = 1.0,
        reward_bias: float = 0.0,
        normalize_returns: bool = False,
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
        self.critic_learning_rate = critic_learning_rate
        self.eta = eta
        self.max_q_backup = max_q_backup
        self.n_diffusion_steps = n_diffusion_steps
        self.beta_schedule = beta_schedule
        self.ema_decay = ema_decay
        self.step_start_ema = step_start_ema
        self.update_ema_every = update_ema_every
        self.max_grad_norm = max_grad_norm
        self.n_action_samples = n_action_samples
        self.selection_temperature = selection_temperature
        self.standardize_selection = standardize_selection
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        self.policy_kwargs.update(
            n_diffusion_steps=self.n_diffusion_steps,
            beta_schedule=self.beta_schedule,
            n_action_samples=self.n_action_samples,
            selection_temperature=self.selection_temperature,
            standardize_selection=self.standardize_selection,
        )
        super()._setup_model()
        self._update_critic_learning_rate()

    def _critic_optimizers(self) -> list[th.optim.Optimizer]:
        """The optimizers ``critic_learning_rate`` applies to: the Q networks', and V's where there is one."""
        optimizers = [self.critic.optimizer]
        if self.policy.use_value_function:
            optimizers.append(self.value_net.optimizer)
        return optimizers

    def _update_critic_learning_rate(self) -> None:
        if self.critic_learning_rate is None:
            return
        learning_rate = FloatSchedule(self.critic_learning_rate)(self._current_progress_remaining)
        for optimizer in self._critic_optimizers():
            update_learning_rate(optimizer, learning_rate)

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        """``lr_schedule`` for every optimizer (SB3's), then ``critic_learning_rate`` for the critics' when set."""
        super()._update_learning_rate(optimizers)
        self._update_critic_learning_rate()

    def _train_step(self, batch: TrainingBatch) -> dict[str, float]:
        """Critic, then actor on the updated critic, then the EMA actor and the target critic (Diffusion-QL's order)."""
        losses = {"critic_loss": self._train_critic(batch)}
        losses.update(self._train_actor(batch))
        self._update_actor_target()
        polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        return losses

    def _critic_target(self, batch: TrainingBatch) -> th.Tensor:
        """y = r + gamma (1 - d) min_i Q_target_i(s', a'), a' ~ pi_EMA(s'); with ``max_q_backup`` the best of 10 a'."""
        next_features = batch.next_features
        if self.max_q_backup:
            # All the samples go through the chain in one batch: the cost is T calls, not 10 T.
            repeated_features = next_features.repeat_interleave(MAX_Q_BACKUP_SAMPLES, dim=0)
            next_actions = self.policy.sample_target_actions(repeated_features, self.train_generator)
            next_q = max_q_backup(self.critic_target(repeated_features, next_actions), MAX_Q_BACKUP_SAMPLES)
        else:
            next_actions = self.policy.sample_target_actions(next_features, self.train_generator)
            next_q = twin_q_min(self.critic_target, next_features, next_actions)
        return batch.returns + batch.bootstrap_discounts * next_q

    def _train_critic(self, batch: TrainingBatch) -> float:
        with th.no_grad():
            target = self._critic_target(batch)
        loss = critic_loss(self.critic(batch.features, batch.actions), target)
        gradient_step(self.critic.optimizer, loss, self.max_grad_norm)
        return loss.item()

    def _improvement_actions(self, features: th.Tensor, prediction: NoisedPrediction) -> th.Tensor:
        """
        a ~ pi_theta(s) for the Q term: the full reverse chain of the current actor, with gradients.

        This is what makes Diffusion-QL's update cost grow with T; the denoising loss's own prediction is not reused.
        """
        return self.policy.schedule.sample(self.actor, features, self.policy.action_dim, self.train_generator)

    def _random_critic(self) -> int:
        """The critic whose Q is maximised in this update: Diffusion-QL flips a fair coin between the twins."""
        return int(th.randint(self.policy.n_critics, (1,), generator=self.train_generator, device=self.device).item())

    def _q_loss(self, q_values: tuple[th.Tensor, ...]) -> th.Tensor:
        """-Q_i / |Q_j|.mean() with i random and j the other twin, as Diffusion-QL's code."""
        chosen = self._random_critic()
        return normalized_q_loss(q_values[chosen], q_values[(chosen + 1) % len(q_values)])

    def _train_actor(self, batch: TrainingBatch) -> dict[str, float]:
        """Eq. 2: the denoising loss on dataset actions plus eta times the normalised -Q of ``_improvement_actions``."""
        prediction = self.policy.noised_prediction(batch.features, batch.actions, self.train_generator)
        bc_loss = mean_denoising_loss(prediction.noise, prediction.predicted_noise)  # Eq. 4
        q_loss = self._q_loss(self.critic(batch.features, self._improvement_actions(batch.features, prediction)))
        loss = diffusion_ql_loss(bc_loss, q_loss, self.eta)  # Eq. 2
        gradient_step(self.actor.optimizer, loss, self.max_grad_norm)
        return {"actor_loss": loss.item(), "bc_loss": bc_loss.item(), "q_loss": q_loss.item()}

    def _update_actor_target(self) -> None:
        """EMA of the actor every ``update_ema_every`` updates once ``step_start_ema`` updates have passed."""
        if self._n_updates >= self.step_start_ema and self._n_updates % self.update_ema_every == 0:
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), 1 - self.ema_decay)
