"""Diffusion behaviour cloning: the DDPM policy trained with the plain denoising loss on the dataset's
actions, no critic; the BC baseline of the paper, and the actor IDQL trains."""

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_coql.common.diffusion import BetaScheduleName
from sb3_coql.common.losses import denoising_loss
from sb3_coql.common.offline_algorithm import OfflineAlgorithm
from sb3_coql.common.type_aliases import TrainingBatch
from sb3_coql.common.utils import gradient_step
from sb3_coql.datasets.offline_data import DatasetSource
from sb3_coql.diffusion_bc.policies import DiffusionBCPolicy, MlpPolicy


class DiffusionBC(OfflineAlgorithm):
    """
    Diffusion behaviour cloning (DiffusionBC)

    Paper: the BC baseline of "Consistent Q-Learning" (Section 5.2), a diffusion policy that copies the
    demonstrations as in Diffusion Policy (Chi et al. 2023, https://arxiv.org/abs/2303.04137). The DDPM
    policy minimises the denoising loss (Eq. 4) on the dataset's actions: no reward is read, no critic is
    built, so on mixed-quality data it reproduces the data's mixture. ``predict`` runs the reverse chain
    once per observation (there is no critic to choose among candidates); ``deterministic=True`` takes the
    densest of ``n_action_samples`` samples, the policy's mode as they estimate it.

    Defaults: the behaviour policy of IDQL (Hansen-Estruch et al. 2023), which is this same loss: T = 5,
    VP schedule, lr 3e-4 with a cosine decay, batch 256; the Mish MLP [256, 256, 256] of Diffusion-QL.

    :param policy: The policy model to use (MlpPolicy)
    :param env: The environment for spaces and evaluation (if registered in Gym, can be str);
        None when the dataset is a Minari dataset that can recover its environment
    :param dataset: A Minari dataset id, a ``minari.MinariDataset``, a D4RL-style ``.hdf5`` / ``.npz`` path,
        or a dict of arrays (observations, actions, rewards, terminals, timeouts, optional next_observations)
    :param learning_rate: learning rate for Adam; it can be a function of the current progress remaining (from 1 to 0)
    :param batch_size: Minibatch size for each gradient update
    :param n_diffusion_steps: number of diffusion steps T
    :param beta_schedule: noise schedule: "vp" (Diffusion-QL, IDQL), "linear" (DDPM) or "cosine" (Improved DDPM)
    :param actor_lr_decay: multiply the learning rate by a cosine decay from 1 to 0, as IDQL
    :param actor_lr_decay_steps: the gradient steps (``num_timesteps``, over every ``learn`` call) after which
        the decayed rate reaches 0 and stays there; set it to the run's total steps (IDQL's jaxrl5 learner:
        2,000,000)
    :param chunk_size: H, the number of consecutive actions the policy denoises as one chunk (Section 4.3),
        cloned from length-H windows inside the dataset's episodes; 1 is single actions
    :param n_action_steps: k <= H, how many actions of each chosen chunk ``predict`` executes, one per call,
        before it replans (default: H); pass ``predict`` its returned ``state`` and ``episode_start``
    :param normalize_observations: normalise observations with the dataset's mean and std (saved with the model)
    :param policy_kwargs: additional arguments to be passed to the policy on creation (network sizes...)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: DiffusionBCPolicy
    supports_online_finetuning: ClassVar[bool] = False

    def __init__(
        self,
        policy: str | type[DiffusionBCPolicy],
        env: GymEnv | str | None,
        dataset: DatasetSource | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 256,
        n_diffusion_steps: int = 5,
        beta_schedule: BetaScheduleName = "vp",
        actor_lr_decay: bool = True,
        actor_lr_decay_steps: int = 2_000_000,
        chunk_size: int = 1,
        n_action_steps: int | None = None,
        normalize_observations: bool = True,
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
            normalize_observations=normalize_observations,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.n_diffusion_steps = n_diffusion_steps
        self.beta_schedule = beta_schedule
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
            **self._chunking_policy_kwargs(),
        )
        super()._setup_model()

    def _train_step(self, batch: TrainingBatch) -> dict[str, float]:
        """Eq. 4 on the dataset's (chunked) actions; cloning reads neither rewards nor next states."""
        prediction = self.policy.noised_prediction(batch.features, batch.actions, self.train_generator)
        loss = denoising_loss(prediction.noise, prediction.predicted_noise)  # Eq. 4
        gradient_step(self.actor.optimizer, loss)
        return {"actor_loss": loss.item()}
