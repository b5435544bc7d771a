"""Efficient Diffusion Policies (EDP): Diffusion-QL's policy improvement on a one-step reconstruction of a
noised dataset action instead of the whole reverse chain, with a TD3 or an IQL critic."""

import math
from typing import Any, ClassVar, Literal

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_coql.common.critics import critic_gradient_step
from sb3_coql.common.diffusion import BetaScheduleName, DiffusionSchedule
from sb3_coql.common.iql_critic import train_iql_q, train_iql_value
from sb3_coql.common.losses import advantage_weights, critic_loss, mean_denoising_loss
from sb3_coql.common.offline_algorithm import OfflineDataRatio, RewardNormalization, WarmupActions
from sb3_coql.common.type_aliases import NoisedPrediction, TrainingBatch
from sb3_coql.common.utils import gradient_step
from sb3_coql.datasets.offline_data import DatasetSource
from sb3_coql.diffusion_ql.diffusion_ql import DiffusionQL, normalized_q_loss
from sb3_coql.edp.policies import EDPPolicy, MlpPolicy

PolicyImprovement = Literal["td3bc", "iql"]
POLICY_IMPROVEMENTS = ("td3bc", "iql")


def action_approximation(
    schedule: DiffusionSchedule, noisy_actions: th.Tensor, t: th.Tensor, predicted_noise: th.Tensor
) -> th.Tensor:
    """
    a^_0 = (a_t - sqrt(1 - alpha-bar_t) eps_theta(a_t, t, s)) / sqrt(alpha-bar_t)  (EDP's action approximation).

    a_t is a dataset action noised by the forward process, so one denoiser call gives an action of the
    policy that is differentiable in theta: the cost of the Q term no longer depends on T.
    """
    return schedule.predict_start_from_noise(noisy_actions, t, predicted_noise)


def reconstruction_log_likelihood(actions: th.Tensor, reconstruction: th.Tensor) -> th.Tensor:
    """
    log N(a_0; a^_0, I), summed over the action dimensions, shape (batch, 1): EDP's stand-in for the intractable
    log pi_theta(a_0 | s), a unit Gaussian around the one-step reconstruction (diffusion/dql.py:267-279,
    ``fixed_std=True``); its gradient reaches theta through a^_0.
    """
    squared_distance = (actions - reconstruction).pow(2).sum(dim=-1, keepdim=True)
    return -0.5 * squared_distance - 0.5 * actions.shape[-1] * math.log(2 * math.pi)


def edp_awr_loss(bc_loss: th.Tensor, log_likelihood: th.Tensor, weights: th.Tensor) -> th.Tensor:
    """
    L(theta) = L_D(theta) - E[exp(beta (Q(s, a_0) - V(s))) log N(a_0; a^_0, I)]: EDP's IQL policy loss, the
    unweighted denoising loss plus AWR on the reconstruction's likelihood, both with coefficient 1
    (diffusion/dql.py:575-599, ``diff_coef = guide_coef = 1``).
    """
    return bc_loss - (weights * log_likelihood).mean()


class EDP(DiffusionQL):
    """
    Efficient Diffusion Policies (EDP)

    Paper: "Efficient Diffusion Policies for Offline Reinforcement Learning" (Kang et al. 2023),
    https://arxiv.org/abs/2305.20081; code: https://github.com/sail-sg/edp. Action approximation: a dataset
    action is noised to a random step t by the forward process, the denoiser is run once, and the clean
    action it implies, a^_0 = predict_start_from_noise(a_t, t, eps_theta), stands in for a sample of the
    policy, so one update runs the denoiser once with back-propagation for any T. Two policy improvements:

    - ``"td3bc"`` (EDP's locomotion choice): Diffusion-QL's TD3 twin critic, whose target actions come
      from the EMA actor through the fast sampler of :class:`~sb3_coql.edp.policies.EDPPolicy` (at most
      ``n_inference_steps`` denoiser calls without gradient, for any T), and the loss
      L_D + eta (-Q_i(s, a^_0) / E|Q_i(s, a^_0)|) with a random twin i, as EDP's code;
    - ``"iql"`` (EDP's choice outside locomotion: AntMaze, Adroit, Kitchen): IQL's expectile V and twin Q, and the
      policy loss of EDP's code: the unweighted denoising loss plus AWR on a Gaussian around the reconstruction,
      L_D - E[w log N(a_0; a^_0, I)] with w = exp(beta (Q(s, a_0) - V(s))) clipped at 100 (diffusion/dql.py:533-671).

    ``predict`` samples ``n_action_samples`` actions with the fast sampler and picks one by a softmax over Q.

    Defaults: EDP's code (diffusion/dql.py, trainer.py): T = 1000 with DDPM's linear schedule and 15
    sampling steps (its DPM-Solver setting: README, dql.py:88), eta (its ``alpha``) = 2 (dql.py:54), one lr 3e-4
    for every network (dql.py:61 and :117-134: unlike Diffusion-QL, the critics take the same rate), batch 256,
    gamma 0.99, tau 0.005 (trainer.py:70, dql.py:48-49), EMA of the policy with rate 0.005 every 5 updates after
    update 1000 (dql.py:50 and :673-682), IQL expectile 0.7 and temperature 3 (dql.py:84-85), Mish networks of
    [256, 256, 256] (trainer.py:75-76, :88), 50 candidates at inference, chosen by a softmax over Q
    (trainer.py:106 and :154-172); raw observations (trainer.py:89, ``obs_norm=False``). The gradient-norm clip
    1.0 is Diffusion-QL's default (EDP's trainer takes 1 to 10 per dataset from Diffusion-QL's table,
    trainer.py:222; the zoo configs hold it); as EDP's code, it clips every network on its own: the actor, each
    twin Q (not their joint norm) and, for "iql", V (every optimizer is ``clip_by_global_norm`` then Adam,
    dql.py:125-134 and :136-172). On Kitchen and Adroit EDP maps the rewards onto [-1, 1] (trainer.py:451-453,
    ``reward_normalization="min_max"`` in the zoo configs). Each update runs in the order of EDP's code: the actor
    first, on the critics of the last update (dql.py:336-359 for "td3bc"; :601-634 for "iql", after V).

    :param policy: The policy model to use (MlpPolicy)
    :param env: The environment for spaces and evaluation (if registered in Gym, can be str);
        None when the dataset is a Minari dataset that can recover its environment
    :param dataset: A Minari dataset id, a ``minari.MinariDataset``, a D4RL-style ``.hdf5`` / ``.npz`` path,
        or a dict of arrays (observations, actions, rewards, terminals, timeouts, optional next_observations)
    :param learning_rate: learning rate for Adam, the same for every network (EDP);
        it can be a function of the current progress remaining (from 1 to 0)
    :param critic_learning_rate: a rate of its own for the critics (Q and, for "iql", V); None (EDP): ``learning_rate``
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
    :param policy_improvement: "td3bc" (Q maximisation on a^_0, TD3 critic) or "iql" (advantage-weighted
        denoising, IQL critic)
    :param eta: "td3bc" only: weight of the normalised Q term against the denoising loss (EDP's ``alpha``)
    :param expectile: "iql" only: the expectile tau of V's asymmetric loss; 0.5 is SARSA, towards 1 is max-Q
    :param temperature: "iql" only: beta, the inverse temperature of the advantage weights
    :param max_weight: "iql" only: clip of the advantage weights, for stability (IQL and EDP use 100)
    :param max_q_backup: "td3bc" only: bootstrap from the best of 10 EMA-policy actions per next state
    :param n_diffusion_steps: number of diffusion steps T; one update's cost does not depend on it
    :param beta_schedule: noise schedule: "linear" (DDPM, EDP), "vp" (Diffusion-QL) or "cosine" (Improved DDPM)
    :param n_inference_steps: most denoiser calls per sampled action, for the critic's target and ``predict``
        (DDIM over that many steps when T is longer; the whole DDPM chain when T is shorter). The policy keeps
        min(T, n_inference_steps) as its ``n_inference_steps``; changing it on the policy changes both uses
    :param ema_decay: "td3bc" only: decay of the EMA actor that samples the critic's target actions
    :param step_start_ema: "td3bc" only: updates before the EMA starts; until then it keeps its initial weights
    :param update_ema_every: "td3bc" only: the EMA actor is updated every this many updates
    :param max_grad_norm: clip the gradient norm of every network to this value on its own: the actor, each twin Q
        and, for "iql", V (None: no clipping)
    :param n_action_samples: N, the candidate actions sampled per observation by ``predict``
    :param selection_temperature: inverse temperature of the softmax over Q that picks among the candidates
    :param standardize_selection: softmax over Q standardised over the N candidates of each observation,
        (Q - mean) / (std + eps), instead of raw Q: scale-free, the same ``selection_temperature`` gives the same
        sharpness for every reward scale (``reward_scale``, ``normalize_returns``, the dataset's units), as it is
        invariant to any positive affine transform of Q (see :class:`~sb3_coql.common.policies.DiffusionPolicy`)
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model);
        EDP trains on raw observations
    :param reward_normalization: normalise the dataset's rewards before ``reward_scale`` and ``reward_bias``:
        "min_max" (onto [-1, 1], EDP on Kitchen and Adroit), "standardize" ((r - mean) / std) or None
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
    policy: EDPPolicy

    def __init__(
        self,
        policy: str | type[EDPPolicy],
        env: GymEnv | str | None,
        dataset: DatasetSource | None = None,
        learning_rate: float | Schedule = 3e-4,
        critic_learning_rate: float | Schedule | None = None,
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
        policy_improvement: PolicyImprovement = "td3bc",
        eta: float = 2.0,
        expectile: float = 0.7,
        temperature: float = 3.0,
        max_weight: float = 100.0,
        max_q_backup: bool = False,
        n_diffusion_steps: int = 1000,
        beta_schedule: BetaScheduleName = "linear",
        n_inference_steps: int = 15,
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
        if policy_improvement not in POLICY_IMPROVEMENTS:
            raise ValueError(
                f"Unknown policy_improvement {policy_improvement!r}: choose one of {list(POLICY_IMPROVEMENTS)}"
            )
        super().__init__(
            policy,
            env,
            dataset=dataset,
            learning_rate=learning_rate,
            critic_learning_rate=critic_learning_rate,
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
            eta=eta,
            max_q_backup=max_q_backup,
            n_diffusion_steps=n_diffusion_steps,
            beta_schedule=beta_schedule,
            ema_decay=ema_decay,
            step_start_ema=step_start_ema,
            update_ema_every=update_ema_every,
            max_grad_norm=max_grad_norm,
            n_action_samples=n_action_samples,
            selection_temperature=selection_temperature,
            standardize_selection=standardize_selection,
            normalize_observations=normalize_observations,
            reward_normalization=reward_normalization,
            reward_scale=reward_scale,
            reward_bias=reward_bias,
            normalize_returns=normalize_returns,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.policy_improvement = policy_improvement
        self.expectile = expectile
        self.temperature = temperature
        self.max_weight = max_weight
        self.n_inference_steps = n_inference_steps
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        uses_iql = self.policy_improvement == "iql"
        # IQL's critic bootstraps from V(s'), so it needs V and never samples next actions from an EMA actor.
        self.policy_kwargs.update(
            # At most n_inference_steps: a chain no longer than that is sampled exactly (DDPM), a longer one by DDIM.
            n_inference_steps=min(self.n_inference_steps, self.n_diffusion_steps),
            use_value_function=uses_iql,
            use_actor_target=not uses_iql,
        )
        super()._setup_model()

    def _train_step(self, batch: TrainingBatch) -> dict[str, float]:
        """
        EDP's order. "td3bc": the actor on the critic of the last update, then the critic, the EMA actor and the
        target critic (dql.py:336-371: both gradients are taken before either network moves; the critic's target
        uses the EMA actor, which the actor's step does not change). "iql": V, the actor weighted with the new V and
        the target critic of the last update, then Q and the target critic (dql.py:601-646).
        """
        if self.policy_improvement == "td3bc":
            losses = self._train_actor(batch)
            losses["critic_loss"] = self._train_critic(batch)
            self._update_actor_target()
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            return losses
        losses = {"value_loss": train_iql_value(self.policy, batch, self.expectile, self.max_grad_norm)}
        losses.update(self._train_awr_actor(batch))
        losses["critic_loss"] = train_iql_q(self.policy, batch, self.tau, self.max_grad_norm)
        return losses

    def _train_critic(self, batch: TrainingBatch) -> float:
        """Diffusion-QL's TD3 critic step, each twin's gradient clipped on its own as EDP's qf1 and qf2 are."""
        with th.no_grad():
            target = self._critic_target(batch)
        loss = critic_loss(self.critic(batch.features, batch.actions), target)
        critic_gradient_step(self.critic, loss, self.max_grad_norm)
        return loss.item()

    def _improvement_actions(self, features: th.Tensor, prediction: NoisedPrediction) -> th.Tensor:
        """a^_0 from the denoising loss's own prediction: no extra denoiser call, gradients through eps_theta."""
        return action_approximation(
            self.policy.schedule, prediction.noisy_actions, prediction.t, prediction.predicted_noise
        )

    def _q_loss(self, q_values: tuple[th.Tensor, ...]) -> th.Tensor:
        """-Q_i / |Q_i|.mean() with i random: EDP's code normalises each twin by its own magnitude."""
        chosen = self._random_critic()
        return normalized_q_loss(q_values[chosen], q_values[chosen])

    def _train_awr_actor(self, batch: TrainingBatch) -> dict[str, float]:
        """EDP's IQL policy loss on dataset actions: the weights use Q and V only, so no action is sampled."""
        prediction = self.policy.noised_prediction(batch.features, batch.actions, self.train_generator)
        with th.no_grad():
            weights = advantage_weights(
                self.policy.q_value(batch.features, batch.actions),
                self.value_net(batch.features),
                self.temperature,
                self.max_weight,
            )
        bc_loss = mean_denoising_loss(prediction.noise, prediction.predicted_noise)  # Eq. 4
        reconstruction = self._improvement_actions(batch.features, prediction)
        log_likelihood = reconstruction_log_likelihood(batch.actions, reconstruction)
        loss = edp_awr_loss(bc_loss, log_likelihood, weights)
        gradient_step(self.actor.optimizer, loss, self.max_grad_norm)
        return {"actor_loss": loss.item(), "mean_advantage_weight": weights.mean().item()}
