"""The offline training base every algorithm of the package shares: an SB3 ``OffPolicyAlgorithm`` whose
``learn`` runs gradient steps on a fixed dataset instead of collecting experience."""

import math
import sys
import time
from collections.abc import Callable
from typing import Any, ClassVar, Literal, TypeVar, get_args

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import recursive_getattr
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import update_learning_rate

from sb3_coql.common.buffers import OfflineReplayBuffer
from sb3_coql.common.chunking import chunk_bootstrap_discounts, discounted_chunk_returns, resolve_n_action_steps
from sb3_coql.common.policies import OfflinePolicy
from sb3_coql.common.save_util import CheckedSaveLoadMixin
from sb3_coql.common.type_aliases import TrainingBatch
from sb3_coql.datasets import DatasetError, DatasetSource, OfflineData, load_offline_data, resolve_env

SelfOfflineAlgorithm = TypeVar("SelfOfflineAlgorithm", bound="OfflineAlgorithm")
# What acts in the env during the first ``learning_starts`` steps of online fine-tuning (see ``warmup_actions``).
WarmupActions = Literal["policy", "random"]
WARMUP_ACTIONS: tuple[WarmupActions, ...] = ("policy", "random")
# The offline share of each batch: a fixed share, None (uniform over both), or a schedule of the online buffer.
OfflineDataRatio = float | None | Callable[[float], float]


def cosine_decay(step: int, decay_steps: int) -> float:
    """
    Factor of the actor's learning rate after ``step`` gradient steps: 1 at step 0, 0 from ``decay_steps`` on
    (``optax.cosine_decay_schedule``, which IQL and IDQL use).

    It depends on the step count only, never on a ``learn`` call's ``total_timesteps``, so a run split into
    several ``learn`` calls (or saved, loaded and resumed) decays exactly as one run does.
    """
    fraction = min(step, decay_steps) / decay_steps
    return 0.5 * (1.0 + math.cos(math.pi * fraction))


# IQL (Kostrikov et al. 2022) rescales locomotion rewards so that the dataset's returns span this range.
IQL_RETURN_RANGE = 1000.0

RewardNormalization = Literal["standardize", "min_max"]


def reward_normalization(rewards: np.ndarray, mode: RewardNormalization) -> tuple[float, float]:
    """
    (scale, bias) such that scale * r + bias is the dataset's rewards normalised by ``mode``:

    - ``"standardize"``: (r - mean) / std, Diffusion-QL's ``reward_tune='normalize'`` on pen
      (utils/data_sampler.py:25-26; torch's ``std`` is the unbiased one);
    - ``"min_max"``: 2 (r - min) / (max - min) - 1, the rewards mapped onto [-1, 1] as EDP does on Kitchen and
      Adroit (diffusion/trainer.py:451-453).

    :param rewards: every reward of the dataset
    :param mode: "standardize" or "min_max"
    :raises DatasetError: when the rewards are constant, so that they have no scale to normalise by
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    if mode == "standardize":
        center, spread = rewards.mean(), rewards.std(ddof=1) if len(rewards) > 1 else 0.0
    else:
        center, spread = (rewards.max() + rewards.min()) / 2, (rewards.max() - rewards.min()) / 2
    if not spread > 0:
        raise DatasetError(
            f"reward_normalization={mode!r} needs rewards that vary, but every reward of the dataset is "
            f"{rewards[0] if len(rewards) else 'absent'}. Fix: set reward_normalization=None (and reward_scale / "
            "reward_bias if the rewards need a transform)."
        )
    return float(1 / spread), float(-center / spread)


class TrainingDivergedError(FloatingPointError, ValueError):
    """
    A loss became NaN or inf; the message names the loss and the gradient step.

    It is also a ``ValueError`` so that hyperparameter searches that prune failed trials on ``ValueError``
    (rl_zoo3's ``--optimize``) prune a diverging trial instead of stopping the whole worker.
    """


def check_offline_data_ratio(ratio: OfflineDataRatio) -> None:
    """Raise if ``ratio`` is none of the forms ``offline_data_ratio`` takes."""
    if ratio is None or callable(ratio):
        return
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0.0 <= ratio <= 1.0:
        raise ValueError(
            f"offline_data_ratio must lie in [0, 1] (the share of each batch drawn from the offline data), be None "
            f"(uniform over offline and online data) or be a schedule such as LinearSchedule(1.0, 0.5, 0.1), "
            f"got {ratio!r}"
        )


def check_reward_normalization(mode: Any, normalize_returns: bool) -> None:
    """Refuse an unknown ``reward_normalization`` and one combined with ``normalize_returns`` (both rescale)."""
    if mode not in (None, *get_args(RewardNormalization)):
        raise ValueError(
            f"Unknown reward_normalization {mode!r}: choose one of {[None, *get_args(RewardNormalization)]}"
        )
    if mode is not None and normalize_returns:
        raise ValueError(
            f"reward_normalization={mode!r} and normalize_returns=True both rescale the rewards. "
            "Fix: choose one of them."
        )


def check_online_actor_learning_rate(online_actor_learning_rate: float | None) -> None:
    """Raise unless ``online_actor_learning_rate`` is None or a finite number >= 0."""
    if online_actor_learning_rate is None:
        return
    if (
        isinstance(online_actor_learning_rate, bool)
        or not isinstance(online_actor_learning_rate, (int, float, np.floating, np.integer))
        or not np.isfinite(online_actor_learning_rate)
        or online_actor_learning_rate < 0
    ):
        raise ValueError(
            f"online_actor_learning_rate must be None or a finite number >= 0, got {online_actor_learning_rate!r}. "
            "Fix: None keeps the actor's offline schedule (restarted by learn(online=True)), 0.0 freezes the actor, "
            "e.g. 1e-4 fine-tunes it at that constant rate."
        )


def check_warmup_actions(warmup_actions: str) -> None:
    """Raise if ``warmup_actions`` is not one of :data:`WARMUP_ACTIONS`."""
    if warmup_actions not in WARMUP_ACTIONS:
        raise ValueError(
            f"warmup_actions must be one of {WARMUP_ACTIONS}, got {warmup_actions!r}: 'policy' lets the offline policy "
            "act during the first learning_starts env steps, 'random' takes SB3's uniformly random actions (as SAC)."
        )


class OfflineAlgorithm(CheckedSaveLoadMixin, OffPolicyAlgorithm):
    """
    Base for offline RL algorithms: trains from a fixed dataset and never steps the environment.

    ``train`` is a template: it samples a :class:`~sb3_coql.common.type_aliases.TrainingBatch` and hands it to the
    algorithm's ``_train_step(batch) -> dict[str, float]``, which holds that algorithm's update and returns its
    losses; the base logs them and stops on a non-finite one. A new algorithm implements ``_train_step`` (and
    ``_setup_model`` for its policy arguments) and nothing of the loop.

    ``learn(total_timesteps)`` runs ``total_timesteps`` gradient steps; SB3 callbacks are called after
    every step, so ``EvalCallback``, ``CheckpointCallback`` and the progress bar work unchanged.
    ``num_timesteps`` counts gradient steps. The dataset is not saved with the model: pass it again to
    ``load(..., dataset=...)`` or ``set_dataset`` to continue training.

    ``learn(total_timesteps, online=True)`` fine-tunes in the env through SB3's own off-policy loop
    (``collect_rollouts``): ``total_timesteps`` counts env steps, ``train_freq``, ``gradient_steps`` and
    ``learning_starts`` mean what they mean in SAC, transitions go into SB3's ``ReplayBuffer`` (``self.replay_buffer``,
    saved with ``save_replay_buffer``), and every batch mixes the offline data (``self.offline_buffer``, never
    modified) with the online data in the ratio ``offline_data_ratio``. During the first ``learning_starts`` env steps
    (no gradient step yet, as in SAC) the offline policy itself collects, unless ``warmup_actions="random"``.

    :param policy: The policy model to use (MlpPolicy)
    :param env: The environment used for evaluation and for its spaces (if registered in Gym, can be str).
        Can be None when the dataset is a Minari dataset that can recover its environment.
    :param dataset: A Minari dataset id, a ``minari.MinariDataset``, a D4RL-style ``.hdf5`` / ``.npz`` path,
        or a dict of arrays (observations, actions, rewards, terminals, timeouts, optional next_observations)
    :param learning_rate: learning rate for Adam, shared by all networks;
        it can be a function of the current progress remaining (from 1 to 0)
    :param batch_size: Minibatch size for each gradient update
    :param tau: the soft update coefficient of the target critic ("Polyak update", between 0 and 1)
    :param gamma: the discount factor
    :param buffer_size: online fine-tuning only: size of the replay buffer of online transitions
    :param learning_starts: online fine-tuning only: env steps collected before the first gradient step (SAC's
        meaning); what acts during them is ``warmup_actions``
    :param warmup_actions: online fine-tuning only: what acts during the first ``learning_starts`` env steps.
        ``"policy"`` (the default): the offline policy explores as ``predict(obs, deterministic=False)`` does (the
        stochastic energy-based selection of the diffusion methods, IQL's Gaussian sample); ``"random"``: SB3's
        uniformly random actions, as in SAC. SAC warms up at random because its fresh policy knows nothing; here
        the policy is the reason to fine-tune, and uniform actions would fill the first updates' online data with
        a behaviour it never shows
    :param train_freq: online fine-tuning only: update every ``train_freq`` env steps, or ``(n, "episode")``
    :param gradient_steps: online fine-tuning only: gradient steps after each rollout (-1: as many as env steps)
    :param online_actor_learning_rate: online fine-tuning only: the actor's constant learning rate during
        ``learn(online=True)``; ``None`` (the default) keeps the offline schedule, which an online ``learn`` restarts
        with ``num_timesteps`` (SB3's convention), cosine decay included. ``0.0`` freezes the actor: the critics
        still learn from the online data and reach the actions through the selection among candidates (CoQL, IDQL,
        DiffusionQL, EDP). A diffusion actor trained offline to the end of a decay and restarted at its full rate
        can collapse within a few thousand online updates (CoQL on navigation, README "Offline-to-online fine-tuning")
    :param offline_data_ratio: share of every batch drawn from the offline dataset once online data exists:
        0.5 is RLPD's symmetric sampling (the default); ``None`` samples uniformly over the union of both, which is
        IQL's fine-tuning (online transitions appended to the offline data); or a schedule of the share that follows
        the online buffer's growth: SB3's ``LinearSchedule`` (or any function) called, as SB3 calls learning-rate
        schedules, with a value going from 1 to 0, here the replay buffer's free capacity
        ``1 - n_online / buffer_size``. ``LinearSchedule(1.0, 0.5, 0.1)`` starts all offline and reaches 50/50 once
        the buffer holds ``0.1 * buffer_size`` transitions, so the first updates do not draw half of every batch
        from a handful of online transitions. It counts transitions held, not a ``learn`` call's progress, so split
        and resumed runs mix as one run does. SB3's schedule classes are saved as numbers; any other function only
        pickled (``save`` warns)
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model)
    :param reward_scale: every reward is replaced by ``reward_scale * r + reward_bias`` for training
    :param reward_bias: see ``reward_scale`` (IQL uses -1 on AntMaze)
    :param normalize_returns: multiply rewards by 1000 / (max return - min return) of the dataset's episodes,
        as IQL does on locomotion (applied on top of ``reward_scale``)
    :param reward_normalization: normalise the dataset's rewards before ``reward_scale`` and ``reward_bias``:
        "standardize" ((r - mean) / std, Diffusion-QL's ``reward_tune='normalize'`` on pen), "min_max" (onto
        [-1, 1], EDP's Kitchen and Adroit) or None (rewards as they are); see :func:`reward_normalization`
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy: OfflinePolicy
    offline_buffer: OfflineReplayBuffer | None
    # The online transitions of ``learn(online=True)`` (None until then), in SB3's own buffer.
    replay_buffer: ReplayBuffer | None
    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {}
    # Whether online data can improve the algorithm (DiffusionBC reads no rewards, so it cannot).
    supports_online_finetuning: ClassVar[bool] = True
    # H and k of action chunking (Section 4.3): the algorithms with chunked diffusion policies (CoQL, IDQL,
    # DiffusionBC) set them with ``_set_chunking``; the others learn and act one action at a time.
    chunk_size: int = 1
    n_action_steps: int = 1
    # Cosine decay of the actor's learning rate (IQL, IDQL, DiffusionBC set it with ``_set_actor_lr_decay``).
    actor_lr_decay: bool = False
    actor_lr_decay_steps: int = 1_000_000
    # The actor's learning rate during learn(online=True); None: its offline schedule (models saved before it existed).
    online_actor_learning_rate: float | None = None

    def __init__(
        self,
        policy: str | type[BasePolicy],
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
        check_offline_data_ratio(offline_data_ratio)
        check_warmup_actions(warmup_actions)
        check_online_actor_learning_rate(online_actor_learning_rate)
        check_reward_normalization(reward_normalization, normalize_returns)
        offline_data = load_offline_data(dataset) if dataset is not None else None
        env = resolve_env(env, offline_data)
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            # A copy: subclasses add their policy arguments to it, and the caller's dict may be shared.
            policy_kwargs=None if policy_kwargs is None else dict(policy_kwargs),
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
        )
        self.normalize_observations = normalize_observations
        self.reward_scale = reward_scale
        self.reward_bias = reward_bias
        self.normalize_returns = normalize_returns
        self.reward_normalization = reward_normalization
        self.offline_data_ratio = offline_data_ratio
        self.warmup_actions = warmup_actions
        self.online_actor_learning_rate = online_actor_learning_rate
        self.offline_buffer = None
        self._online = False
        self._offline_data = offline_data
        self.train_generator: th.Generator | None = None
        self._rng_states: dict[str, th.Tensor] = {}
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self._convert_train_freq()
        # A loaded model that has trained continues its run: the action space's generator (SB3's uniform warm-up
        # actions, saved with the space) goes on where it was saved instead of restarting from the seed.
        action_generator = self.action_space._np_random if self.num_timesteps > 0 else None
        self.set_random_seed(self.seed)
        if action_generator is not None:
            self.action_space._np_random = action_generator
        self.policy = self.policy_class(
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            **self.policy_kwargs,
        )
        self.policy = self.policy.to(self.device)
        self.train_generator = th.Generator(device=self.device)
        self._seed_generators(self.seed)
        self._create_aliases()
        if self._offline_data is not None:
            self.set_dataset(self._offline_data)

    def _create_aliases(self) -> None:
        """Attributes pointing at the policy's networks, as SB3's SAC/TD3 have (``self.actor``, ``self.critic``...)."""
        self.actor = self.policy.actor
        if self.policy.use_critic:
            self.critic = self.policy.critic
            self.critic_target = self.policy.critic_target
        if self.policy.use_value_function:
            self.value_net = self.policy.value_net
        if getattr(self.policy, "use_actor_target", False):
            self.actor_target = self.policy.actor_target

    def _seed_generators(self, seed: int | None) -> None:
        # Separate streams: the order of training draws must not shift what predict() samples.
        if self.train_generator is not None:
            if seed is None:
                self.train_generator.seed()
            else:
                self.train_generator.manual_seed(seed)
        if getattr(self, "policy", None) is not None:
            self.policy.seed_sampling(None if seed is None else seed + 1)

    def set_random_seed(self, seed: int | None = None) -> None:
        """Seed python, numpy, torch, the env, and the model's own generators (training batches and noise, predict)."""
        super().set_random_seed(seed)
        self._seed_generators(seed)

    def set_dataset(self, dataset: DatasetSource) -> None:
        """
        Train on ``dataset`` from now on: it is checked against the model's spaces and copied to the device.

        Observation statistics are taken from it only before the first gradient step, so a loaded
        model keeps the normalisation it was trained with.
        """
        data = load_offline_data(dataset, self.observation_space, self.action_space)
        if self.num_timesteps == 0 and self.normalize_observations:
            self.policy.set_observation_normalization(data.observations.mean(axis=0), data.observations.std(axis=0))
        # Online rewards get the same transform as the dataset's (see _sample_online).
        self._training_reward_scale, self._training_reward_bias = self._reward_transform_for(data)
        self.offline_buffer = OfflineReplayBuffer(
            data,
            self.action_space,  # type: ignore[arg-type]
            self.device,
            reward_scale=self._training_reward_scale,
            reward_bias=self._training_reward_bias,
        )
        self._offline_data = data
        self.dataset_source = data.source

    def _reward_transform_for(self, data: OfflineData) -> tuple[float, float]:
        """
        (scale, bias) of every training reward, r -> scale * r + bias: ``reward_scale`` times the rewards
        normalised by ``reward_normalization`` or IQL's return normalisation (``normalize_returns``), plus
        ``reward_bias``.
        """
        if self.reward_normalization is not None:
            normalization_scale, normalization_bias = reward_normalization(data.rewards, self.reward_normalization)
            return self.reward_scale * normalization_scale, self.reward_scale * normalization_bias + self.reward_bias
        if not self.normalize_returns:
            return self.reward_scale, self.reward_bias
        returns = data.episode_returns
        spread = float(returns.max() - returns.min())
        if spread <= 0:
            raise DatasetError(
                f"normalize_returns=True needs episodes with different returns, but every episode of {data.source} "
                f"returns {returns[0]:.3f}: set normalize_returns=False or use reward_scale instead."
            )
        return self.reward_scale * IQL_RETURN_RANGE / spread, self.reward_bias

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + [  # noqa: RUF005
            "actor",
            "critic",
            "critic_target",
            "value_net",
            "actor_target",
            "train_generator",
            "_rng_states",
            "_offline_data",
            "offline_buffer",
            "_online",
        ]

    def _optimizer_names(self) -> list[str]:
        """Attributes (dotted) of every optimizer the algorithm steps; saved and scheduled."""
        names = ["actor.optimizer"]
        if self.policy.use_critic:
            names.append("critic.optimizer")
        if self.policy.use_value_function:
            names.append("value_net.optimizer")
        return names

    def _optimizers(self) -> list[th.optim.Optimizer]:
        return [recursive_getattr(self, name) for name in self._optimizer_names()]

    def _set_actor_lr_decay(self, actor_lr_decay: bool, actor_lr_decay_steps: int) -> None:
        """Store whether and over how many gradient steps the actor's learning rate decays (saved with the model)."""
        if isinstance(actor_lr_decay_steps, bool) or not isinstance(actor_lr_decay_steps, (int, np.integer)):
            raise TypeError(
                f"actor_lr_decay_steps must be an int (a number of gradient steps), got {actor_lr_decay_steps!r}. "
                "Fix: pass e.g. actor_lr_decay_steps=1_000_000, usually the total gradient steps of the run."
            )
        if actor_lr_decay_steps < 1:
            raise ValueError(
                f"actor_lr_decay_steps must be >= 1, got {actor_lr_decay_steps}. Fix: pass the number of gradient "
                "steps over which the actor's learning rate falls to 0, or actor_lr_decay=False for no decay."
            )
        self.actor_lr_decay = actor_lr_decay
        self.actor_lr_decay_steps = int(actor_lr_decay_steps)

    def _decay_actor_learning_rate(self) -> None:
        """
        Put the actor's optimizer on a cosine-decayed learning rate (IQL and IDQL decay only the actor),
        after ``_update_learning_rate`` has set every optimizer to ``lr_schedule``.

        The decay runs over ``actor_lr_decay_steps`` gradient steps counted by ``num_timesteps`` (saved with the
        model), as CORL's IQL decays over ``max_timesteps``: resuming a run continues the same curve.
        """
        learning_rate = self.lr_schedule(self._current_progress_remaining) * cosine_decay(
            self.num_timesteps, self.actor_lr_decay_steps
        )
        update_learning_rate(self.actor.optimizer, learning_rate)
        self.logger.record("train/actor_learning_rate", learning_rate)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", *self._optimizer_names()], list(self.TORCH_GENERATOR_VARIABLES)

    def _set_chunking(self, chunk_size: int, n_action_steps: int | None) -> None:
        """Store H and k (saved with the model); k defaults to H."""
        self.n_action_steps = resolve_n_action_steps(chunk_size, n_action_steps)
        self.chunk_size = chunk_size

    def _chunking_policy_kwargs(self) -> dict[str, int]:
        """The policy arguments that make it denoise and execute chunks of ``chunk_size`` actions."""
        return {"chunk_size": self.chunk_size, "n_action_steps": self.n_action_steps}

    def _sample_noise(self, shape: tuple[int, ...] | th.Size) -> th.Tensor:
        return th.randn(shape, device=self.device, generator=self.train_generator)

    def _require_offline_buffer(self) -> OfflineReplayBuffer:
        if self.offline_buffer is None:
            raise DatasetError(
                f"{type(self).__name__} has no dataset to train on: pass dataset=... to the constructor or to "
                f"{type(self).__name__}.load(), or call model.set_dataset(...)."
            )
        return self.offline_buffer

    def _sample_window_batch(self, batch_size: int, generator: th.Generator | None) -> TrainingBatch:
        """A minibatch of H-step windows of the dataset with their H-step returns and bootstraps (Eq. 12)."""
        windows = self._require_offline_buffer().sample_windows(batch_size, self.chunk_size, generator)
        returns = discounted_chunk_returns(windows.rewards, self.gamma)
        bootstrap_discounts = chunk_bootstrap_discounts(windows.dones, self.gamma, self.chunk_size)
        return self._training_batch(
            windows.observations, windows.actions, returns, bootstrap_discounts, windows.next_observations
        )

    def _sample_training_batch(self, batch_size: int) -> TrainingBatch:
        """
        A minibatch of single transitions (H = 1) or of H-step windows (Eq. 12), see :class:`TrainingBatch`;
        once online data exists, ``offline_data_ratio`` of it from the dataset and the rest from the online buffer.

        Windows only ever lie inside one episode, so a window never runs past a truncation: a truncated
        episode's last windows end at its last transition and still bootstrap from s_{i+H}.
        """
        buffer = self._require_offline_buffer()
        if self.chunk_size > 1:
            return self._sample_window_batch(batch_size, self.train_generator)
        n_offline = self._n_offline_samples(batch_size)
        samples = [buffer.sample(n_offline, self.train_generator)] if n_offline > 0 else []
        if n_offline < batch_size:
            samples.append(self._sample_online(batch_size - n_offline))

        def joined(field: str) -> th.Tensor:
            parts = [getattr(sample, field) for sample in samples]
            return th.cat(parts) if len(parts) > 1 else parts[0]

        return self._training_batch(
            joined("observations"),
            joined("actions"),
            joined("rewards"),
            self.gamma * (1 - joined("dones")),
            joined("next_observations"),
        )

    def _training_batch(
        self,
        observations: th.Tensor,
        actions: th.Tensor,
        returns: th.Tensor,
        bootstrap_discounts: th.Tensor,
        next_observations: th.Tensor,
    ) -> TrainingBatch:
        return TrainingBatch(
            features=self.policy.observation_features(observations),
            # (batch, H, env_action_dim) -> (batch, H * env_action_dim), the layout predict unflattens.
            actions=actions.flatten(start_dim=1),
            returns=returns,
            bootstrap_discounts=bootstrap_discounts,
            next_features=self.policy.observation_features(next_observations),
        )

    def _n_online_transitions(self) -> int:
        if self.replay_buffer is None:
            return 0
        return (self.replay_buffer.buffer_size if self.replay_buffer.full else self.replay_buffer.pos) * self.n_envs

    def _offline_share(self) -> float | None:
        """
        The share of the next batch drawn from the offline data once online data exists, or None (uniform over
        both); a schedule is called with the online buffer's free capacity, 1 (empty) to 0 (full).
        """
        ratio = self.offline_data_ratio
        if not callable(ratio):
            return ratio
        assert self.replay_buffer is not None
        capacity = self.replay_buffer.buffer_size * self.n_envs
        free_capacity = 1.0 - self._n_online_transitions() / capacity
        share = float(ratio(free_capacity))
        if not 0.0 <= share <= 1.0:
            raise ValueError(
                f"offline_data_ratio's schedule {ratio!r} returned {share} at free capacity {free_capacity:.4f}: "
                "it must return the offline share of the batch, in [0, 1]."
            )
        return share

    def _n_offline_samples(self, batch_size: int) -> int:
        """How many rows of the next batch come from the offline data: all of them until online data exists."""
        n_online = self._n_online_transitions()
        if n_online == 0:
            return batch_size
        share = self._offline_share()
        if share is not None:
            return round(share * batch_size)
        # Uniform over the union: each row is offline with probability N_offline / (N_offline + N_online).
        n_offline = self._require_offline_buffer().n_transitions
        draws = th.rand(batch_size, device=self.device, generator=self.train_generator)
        return int((draws < n_offline / (n_offline + n_online)).sum())

    def _sample_online(self, batch_size: int) -> ReplayBufferSamples:
        """
        Uniform online transitions, drawn with the model's training generator (SB3's ``ReplayBuffer.sample`` draws
        with numpy's global generator, which a saved model does not restore), rewards transformed as the dataset's.
        """
        buffer = self.replay_buffer
        assert buffer is not None
        high = self._n_online_transitions()
        flat = th.randint(high, (batch_size,), device=self.device, generator=self.train_generator)
        flat_indices = flat.cpu().numpy()
        rows, envs = flat_indices // self.n_envs, flat_indices % self.n_envs
        # A truncated episode is not a termination: its last transition still bootstraps (as SB3's buffer).
        terminal = buffer.dones[rows, envs] * (1 - buffer.timeouts[rows, envs])
        rewards = self._training_reward_scale * buffer.rewards[rows, envs] + self._training_reward_bias

        def to_device(array: np.ndarray) -> th.Tensor:
            return th.as_tensor(array, dtype=th.float32, device=self.device)

        return ReplayBufferSamples(
            observations=to_device(buffer.observations[rows, envs]),
            actions=to_device(buffer.actions[rows, envs]),
            next_observations=to_device(buffer.next_observations[rows, envs]),
            dones=to_device(terminal).unsqueeze(1),
            rewards=to_device(rewards).unsqueeze(1),
        )

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """``gradient_steps`` updates, each ``_train_step`` on a fresh minibatch, with the losses logged."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self._optimizers())
        if self._online and self.online_actor_learning_rate is not None:
            update_learning_rate(self.actor.optimizer, self.online_actor_learning_rate)
            self.logger.record("train/actor_learning_rate", self.online_actor_learning_rate)
        elif self.actor_lr_decay:
            self._decay_actor_learning_rate()
        if self._online and self.offline_data_ratio is not None:
            # A schedule changes the share as the buffer grows: the log shows where it stands.
            self.logger.record("train/offline_data_ratio", self._offline_share())
        for _ in range(gradient_steps):
            losses = self._train_step(self._sample_training_batch(batch_size))
            self._n_updates += 1
            self._record_losses(losses)

    def _train_step(self, batch: TrainingBatch) -> dict[str, float]:
        """One update of the algorithm's networks on ``batch``; returns the losses to log by name."""
        raise NotImplementedError

    def learn(
        self: SelfOfflineAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = None,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        online: bool = False,
    ) -> SelfOfflineAlgorithm:
        """
        Run ``total_timesteps`` gradient steps on the dataset, or with ``online=True`` fine-tune for
        ``total_timesteps`` env steps through SB3's off-policy loop (as ``SAC.learn``).

        :param total_timesteps: number of gradient steps (offline) or of env steps (online)
        :param callback: callback(s) called after every gradient step (offline) or env step (online)
        :param log_interval: log (stdout, csv, TensorBoard) every ``log_interval`` gradient steps (offline,
            default 1000) or episodes (online, default 4, as SB3's off-policy algorithms)
        :param tb_log_name: the name of the run for TensorBoard logging (default: the algorithm's class name)
        :param reset_num_timesteps: whether to reset the step counter (``False`` continues a run)
        :param progress_bar: display a progress bar using tqdm and rich
        :param online: collect experience in the env and train on offline and online data mixed
            (``offline_data_ratio``); the dataset itself is never modified
        """
        self._require_offline_buffer()
        tb_log_name = tb_log_name or type(self).__name__
        if online:
            return self._learn_online(
                total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar
            )
        log_interval = 1000 if log_interval is None else log_interval
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        while self.num_timesteps < total_timesteps:
            self.train(gradient_steps=1, batch_size=self.batch_size)
            self.num_timesteps += 1
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            callback.update_locals(locals())
            if not callback.on_step():
                break
            if log_interval > 0 and self.num_timesteps % log_interval == 0:
                self._dump_logs()
        callback.on_training_end()
        return self

    def _learn_online(
        self: SelfOfflineAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback,
        log_interval: int | None,
        tb_log_name: str,
        reset_num_timesteps: bool,
        progress_bar: bool,
    ) -> SelfOfflineAlgorithm:
        """``OffPolicyAlgorithm.learn`` itself, with the online buffer created on first use."""
        name = type(self).__name__
        if not self.supports_online_finetuning:
            raise ValueError(
                f"{name} cannot be fine-tuned online: it reads no rewards, so online experience cannot improve it. "
                "Fix: fine-tune an algorithm with a critic (CoQL, IDQL, IQL, DiffusionQL, EDP)."
            )
        if self.chunk_size > 1:
            raise ValueError(
                f"{name} with chunk_size={self.chunk_size} cannot be fine-tuned online yet: the H-step critic learns "
                "from windows of whole episodes, which SB3's replay buffer does not keep. Fix: fine-tune a model "
                "trained with chunk_size=1."
            )
        # Checked again here: attributes a user may change between learn calls, as learning_starts.
        check_offline_data_ratio(self.offline_data_ratio)
        check_warmup_actions(self.warmup_actions)
        check_online_actor_learning_rate(self.online_actor_learning_rate)
        if self.replay_buffer is None:
            self.replay_buffer = ReplayBuffer(
                self.buffer_size,
                self.observation_space,
                self.action_space,
                device=self.device,
                n_envs=self.n_envs,
                handle_timeout_termination=True,
            )
        self._online = True
        try:
            return super().learn(  # type: ignore[return-value]
                total_timesteps,
                callback,
                4 if log_interval is None else log_interval,
                tb_log_name,
                reset_num_timesteps,
                progress_bar,
            )
        finally:
            self._online = False

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: ActionNoise | None = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        SB3's exploration step, except that with ``warmup_actions="policy"`` the policy also acts during the first
        ``learning_starts`` env steps (``predict(obs, deterministic=False)``, SB3's own call after the warm-up).

        :param learning_starts: SB3's warm-up length; the first update still waits for ``self.learning_starts``
        :param action_noise: added to the scaled action, as in SB3 (None here unless a user sets one)
        :param n_envs: number of envs stepping together
        :return: the action to take in the env and the scaled action stored in the replay buffer
        """
        if self.warmup_actions == "policy":
            # Only SB3's choice of uniform actions reads this argument; its update schedule reads the attribute.
            learning_starts = 0
        return super()._sample_action(learning_starts, action_noise, n_envs)

    def _dump_logs(self) -> None:
        """Write the training statistics gathered since the last dump."""
        if self._online:
            super()._dump_logs()  # SB3's: episodes, rollout/ep_rew_mean, success rate, fps
            return
        time_elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        steps_per_second = (self.num_timesteps - self._num_timesteps_at_start) / time_elapsed
        self.logger.record("time/gradient_steps", self.num_timesteps)
        self.logger.record("time/gradient_steps_per_second", round(steps_per_second, 1))
        self.logger.record("time/time_elapsed", int(time_elapsed), exclude="tensorboard")
        if len(self.ep_info_buffer) > 0 and len(self.ep_info_buffer[0]) > 0:
            self.logger.record("rollout/ep_rew_mean", np.mean([info["r"] for info in self.ep_info_buffer]))
        self.logger.dump(step=self.num_timesteps)

    def _record_losses(self, losses: dict[str, float]) -> None:
        """Log this gradient step's losses; a non-finite one stops training before it spreads into every network."""
        step = self._n_updates
        for name, value in losses.items():
            if not math.isfinite(value):
                raise TrainingDivergedError(
                    f"{type(self).__name__}: {name} became {value} at gradient step {step}. Training stopped; the "
                    "networks are already affected, so resume from the last good checkpoint (CheckpointCallback). "
                    "Fix: lower learning_rate, set max_grad_norm where the algorithm has it, or rescale rewards "
                    "(reward_scale / normalize_returns)."
                )
        self.logger.record("train/n_updates", step, exclude="tensorboard")
        for name, value in losses.items():
            self.logger.record_mean(f"train/{name}", value)

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        if self.env is None:
            raise ValueError(
                "learn() needs an env for its spaces and for evaluation callbacks: pass env=... to the "
                "constructor or to load(), or call model.set_env(env)."
            )
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
