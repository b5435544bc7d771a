"""Implicit Diffusion Q-Learning (IDQL): an IQL critic, a diffusion policy that only clones the data, and
inference that re-weights the policy's samples by the critic."""

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_coql.common.diffusion import BetaScheduleName
from sb3_coql.common.iql_critic import train_iql_critic
from sb3_coql.common.losses import denoising_loss
from sb3_coql.common.offline_algorithm import OfflineAlgorithm, OfflineDataRatio, RewardNormalization, WarmupActions
from sb3_coql.common.type_aliases import TrainingBatch
from sb3_coql.common.utils import gradient_step
from sb3_coql.datasets.offline_data import DatasetSource
from sb3_coql.idql.policies import IDQLPolicy, MlpPolicy, SelectionName


class IDQL(OfflineAlgorithm):
    """
    Implicit Diffusion Q-Learning (IDQL)

    Paper: "IDQL: Implicit Q-Learning as an Actor-Critic Method with Diffusion Policies" (Hansen-Estruch,
    Kostrikov, Janner, Grudzien Kuba and Levine 2023), https://arxiv.org/abs/2304.10573. The critic is
    IQL's (expectile V, twin Q with a Polyak target, Eq. 5-7) and never queries the policy. The DDPM
    policy is a behaviour model trained with the plain denoising loss (Eq. 4). The critic acts only at
    inference: ``predict`` samples ``n_action_samples`` actions and draws one with IDQL's expectile
    importance weights |tau - 1(Q - V < 0)| (``selection="expectile"``), a softmax over Q (Section 4.4)
    or the arg-max; ``deterministic=True`` takes the arg-max, as IDQL's evaluation does. It is the
    paper's IDQL baseline, which ablates CoQL's policy update.

    Defaults: IDQL's D4RL settings (launcher/examples/train_ddpm_iql_offline.py:15-82 and
    jaxrl5/agents/ddpm_iql_simple/ddpm_iql_learner.py): expectile 0.7 on locomotion, 0.9 on AntMaze; T = 5, VP
    schedule; N = 64 candidates; lr 3e-4 for every network with a cosine decay of the actor's over 3M steps
    (its ``decay_steps`` and ``max_steps``); the actor's AdamW with weight decay 1e-4, the critics' Adam
    (ddpm_iql_learner.py:117-119, :130, :145; ``policy_kwargs=dict(actor_weight_decay=...)``); tau 0.005;
    [256, 256] critics; raw observations (jaxrl5's ``D4RLDataset`` is ``d4rl.qlearning_dataset`` as it is). Kept
    as options, set by the zoo configs for D4RL rather than by default: IDQL's LN-ResNet denoiser
    (``policy_kwargs=dict(net_arch=IDQL_LN_RESNET)``, ``sb3_coql.common.torch_layers``; the default actor is
    Diffusion-QL's Mish MLP [256, 256, 256], which the navigation comparisons share with CoQL), the LayerNorm at
    the input of V (``policy_kwargs=dict(value_layer_norm=True)``, ddpm_iql_learner.py:71 and :140-143; it needs
    observations of 3 or more dimensions), the EMA actor that samples (``actor_ema_tau=0.001``: it starts from
    the initial weights, which still weigh 0.999^n after n updates, 37% after 1000, so runs of a few thousand
    steps are better off without it) and IDQL's batch of 512 (256 here, the package's and SB3's default).

    Not copied: IDQL's script trains on a random 95% of the transitions and keeps the other 5% to log validation
    losses, an update whose result it discards (examples/states/train_diffusion_offline.py:65 and :72-76,
    jaxrl5/data/dataset.py:131-143). The split only serves that logging and chooses nothing (no checkpoint, no
    hyperparameter), so this trains on every transition, 5% more data than IDQL's runs saw.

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
    :param expectile: the expectile tau of V's asymmetric loss (Eq. 5-6), also the tau of the selection weights
    :param actor_ema_tau: rate of an exponential moving average of the actor, updated after every actor step, that
        ``predict`` samples the candidates with (IDQL: ``actor_tau`` 0.001 from the first update,
        ddpm_iql_simple/ddpm_iql_learner.py:68 and :266-268); None: sample with the trained actor itself
    :param n_diffusion_steps: number of diffusion steps T
    :param beta_schedule: noise schedule: "vp" (IDQL, Diffusion-QL), "linear" (DDPM) or "cosine" (Improved DDPM)
    :param n_action_samples: N, the candidate actions sampled per observation by ``predict``
    :param selection: how ``predict`` picks among the candidates: "expectile" (IDQL's importance weights),
        "softmax" (exp(``selection_temperature`` Q)) or "argmax"
    :param selection_temperature: inverse temperature of the softmax over Q (``selection="softmax"`` only)
    :param standardize_selection: ``selection="softmax"`` only: softmax over Q standardised over the N candidates of
        each observation, (Q - mean) / (std + eps), instead of raw Q: scale-free, the same ``selection_temperature``
        gives the same sharpness for every reward scale (``reward_scale``, ``normalize_returns``, the dataset's
        units), as it is invariant to any positive affine transform of Q; the expectile weights and the arg-max
        do not use it
    :param actor_lr_decay: multiply the actor's learning rate by a cosine decay from 1 to 0, as IDQL; the
        critics keep ``learning_rate``
    :param actor_lr_decay_steps: the gradient steps (``num_timesteps``, over every ``learn`` call) after which
        the decayed rate reaches 0 and stays there; set it to the run's total steps (IDQL: 3,000,000,
        ddpm_iql_simple/ddpm_iql_learner.py:79 and the launcher's ``decay_steps``)
    :param chunk_size: H, the number of consecutive actions the policy denoises and the critics score as one
        chunk (Section 4.3); the critic learns from H-step windows with the H-step backup of Eq. 12. 1 is
        single actions
    :param n_action_steps: k <= H, how many actions of each chosen chunk ``predict`` executes, one per call,
        before it replans (default: H); pass ``predict`` its returned ``state`` and ``episode_start``
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model);
        IDQL trains on raw observations
    :param reward_scale: every reward becomes ``reward_scale * r + reward_bias`` for training
    :param reward_bias: see ``reward_scale`` (IDQL uses -1 on AntMaze)
    :param normalize_returns: scale rewards by 1000 / (max - min episode return), as IDQL on locomotion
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
    policy: IDQLPolicy

    def __init__(
        self,
        policy: str | type[IDQLPolicy],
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
        actor_ema_tau: float | None = None,
        n_diffusion_steps: int = 5,
        beta_schedule: BetaScheduleName = "vp",
        n_action_samples: int = 64,
        selection: SelectionName = "expectile",
        selection_temperature: float = 1.0,
        standardize_selection: bool = False,
        actor_lr_decay: bool = True,
        actor_lr_decay_steps: int = 3_000_000,
        chunk_size: int = 1,
        n_action_steps: int | None = None,
        normalize_observations: bool = False,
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
        self.actor_ema_tau = actor_ema_tau
        self.n_diffusion_steps = n_diffusion_steps
        self.beta_schedule = beta_schedule
        self.n_action_samples = n_action_samples
        self.selection = selection
        self.selection_temperature = selection_temperature
        self.standardize_selection = standardize_selection
        self._set_actor_lr_decay(actor_lr_decay, actor_lr_decay_steps)
        self._set_chunking(chunk_size, n_action_steps)
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        # A new dict: SB3 keeps the caller's policy_kwargs, which may be shared with other models.
        self.policy_kwargs = dict(
            self.policy_kwargs,
            n_diffusion_steps=self.n_diffusion_steps,
            beta_schedule=self.beta_schedule,
            n_action_samples=self.n_action_samples,
            selection=self.selection,
            selection_temperature=self.selection_temperature,
            standardize_selection=self.standardize_selection,
            expectile=self.expectile,
            use_actor_target=self.actor_ema_tau is not None,
            **self._chunking_policy_kwargs(),
        )
        super()._setup_model()

    def _train_step(self, batch: TrainingBatch) -> dict[str, float]:
        """
        IQL's V and Q (Eq. 6-7), and the behaviour model: the critic does not enter the policy's loss (Eq. 4), so
        the order of the two (IDQL's code updates the actor first, ddpm_iql_learner.py:306-310) changes nothing.
        Then the EMA actor, if any.
        """
        losses = train_iql_critic(self.policy, batch, self.expectile, self.tau)
        prediction = self.policy.noised_prediction(batch.features, batch.actions, self.train_generator)
        loss = denoising_loss(prediction.noise, prediction.predicted_noise)  # Eq. 4
        gradient_step(self.actor.optimizer, loss)
        if self.actor_ema_tau is not None:
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.actor_ema_tau)
        return {**losses, "actor_loss": loss.item()}
