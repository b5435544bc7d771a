"""Implicit Q-Learning (IQL): the expectile critic every algorithm of the package shares, and a Gaussian
policy extracted from it by advantage-weighted regression; the non-diffusion reference."""

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_coql.common.iql_critic import train_iql_q, train_iql_value
from sb3_coql.common.losses import advantage_weights
from sb3_coql.common.offline_algorithm import OfflineAlgorithm, OfflineDataRatio, RewardNormalization, WarmupActions
from sb3_coql.common.type_aliases import TrainingBatch
from sb3_coql.common.utils import gradient_step
from sb3_coql.datasets.offline_data import DatasetSource
from sb3_coql.iql.policies import IQLPolicy, MlpPolicy


def awr_loss(log_prob: th.Tensor, weights: th.Tensor) -> th.Tensor:
    """
    L_pi = -E[exp(beta (Q(s, a) - V(s))) log pi(a | s)]  (Eq. 8).

    Eq. 8 is typeset as the objective to maximise; the loss is its negation.
    """
    return -(weights * log_prob).mean()


class IQL(OfflineAlgorithm):
    """
    Implicit Q-Learning (IQL)

    Paper: "Offline Reinforcement Learning with Implicit Q-Learning" (Kostrikov, Nair and Levine, ICLR 2022),
    https://arxiv.org/abs/2110.06169. V is an expectile of the target twin Q over the dataset's actions
    (Eq. 5-6), Q regresses on r + gamma V(s') (Eq. 7), so no action outside the dataset is ever scored.
    The Gaussian policy is extracted by advantage-weighted regression (Eq. 8): the dataset's actions are
    cloned with weights exp(beta (Q - V)), clipped at ``max_weight``. ``predict(deterministic=True)`` is
    the policy's mean.

    Defaults: IQL's locomotion settings (configs/mujoco_config.py and learner.py of ikostrikov/implicit_q_learning:
    expectile 0.7, temperature beta 3, weight clip 100 (actor.py), lr 3e-4 with a cosine decay of the actor's
    learning rate over the run (learner.py:85-88), batch 256 (train_offline.py:25), tau 0.005, [256, 256] ReLU
    networks, no dropout; Kitchen and Adroit take configs/kitchen_config.py: beta 0.5 and actor dropout 0.1, in the
    zoo configs) and raw observations (train_offline.py:55-76 feeds ``d4rl.qlearning_dataset`` as it is, only the
    rewards are rescaled). Each update runs in the order of IQL's code (learner.py:32-39): V, then the actor with the
    new V and the target critic before this update's Polyak step, then Q and the target critic.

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
        offline schedule, restarted; IQL's own fine-tuning runs the actor at a constant 3e-4). IQL acts with its
        Gaussian alone, so a frozen actor (0.0) cannot improve online
    :param expectile: the expectile tau of V's asymmetric loss (Eq. 5-6); 0.5 is SARSA, towards 1 is max-Q
        (IQL: 0.7 on locomotion, 0.9 on AntMaze)
    :param temperature: beta, the inverse temperature of the advantage weights (Eq. 8; IQL: 3 on
        locomotion, 10 on AntMaze)
    :param max_weight: clip of the advantage weights, for stability (IQL uses 100)
    :param actor_lr_decay: multiply the actor's learning rate by a cosine decay from 1 to 0, as IQL; the
        critics keep ``learning_rate``
    :param actor_lr_decay_steps: the gradient steps (``num_timesteps``, over every ``learn`` call) after which
        the decayed rate reaches 0 and stays there; set it to the run's total steps (IQL: 1,000,000)
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model);
        IQL trains on raw observations
    :param reward_scale: every reward becomes ``reward_scale * r + reward_bias`` for training
    :param reward_bias: see ``reward_scale`` (IQL uses -1 on AntMaze)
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
    policy: IQLPolicy

    def __init__(
        self,
        policy: str | type[IQLPolicy],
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
        actor_lr_decay: bool = True,
        actor_lr_decay_steps: int = 1_000_000,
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
        self.temperature = temperature
        self.max_weight = max_weight
        self._set_actor_lr_decay(actor_lr_decay, actor_lr_decay_steps)
        if _init_setup_model:
            self._setup_model()

    def _train_step(self, batch: TrainingBatch) -> dict[str, float]:
        """
        V (Eq. 6), Eq. 8 on the dataset's actions weighted with the new V and the target critic, then Q (Eq. 7) and
        the target critic: IQL's order (learner.py:32-39), so the weights read the target critic of the last update.
        """
        value_loss = train_iql_value(self.policy, batch, self.expectile)
        with th.no_grad():
            weights = advantage_weights(
                self.policy.q_value(batch.features, batch.actions),
                self.value_net(batch.features),
                self.temperature,
                self.max_weight,
            )
        loss = awr_loss(self.actor.log_prob(batch.features, batch.actions), weights)  # Eq. 8
        gradient_step(self.actor.optimizer, loss)
        critic_loss = train_iql_q(self.policy, batch, self.tau)
        return {
            "value_loss": value_loss,
            "critic_loss": critic_loss,
            "actor_loss": loss.item(),
            "mean_advantage_weight": weights.mean().item(),
        }
