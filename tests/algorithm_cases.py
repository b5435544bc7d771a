"""
The test suite's one model factory, the table of every algorithm of the package (and the variants that
change what it trains) with the settings that make it small and fast on the good/bad task, and what the
tests compare and count models with.

The shared suite (tests/test_algorithms.py, tests/test_reliability.py) runs every behaviour the package owes
its users on every case of ALGORITHM_CASES: a new algorithm gets the whole suite by one line here.
"""

import inspect
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import Env

from sb3_coql import EDP, IDQL, IQL, CoQL, DiffusionBC, DiffusionQL
from sb3_coql.common.offline_algorithm import OfflineAlgorithm
from sb3_coql.common.policies import DiffusionPolicy
from tests.good_bad import SMALL_NETWORKS

# What every test model shares unless a test says otherwise: small networks and batches, a fixed seed.
# The observations the suite compares predictions on.
OBSERVATIONS = np.random.default_rng(0).uniform(-1, 1, (5, 2)).astype(np.float32)
FAST_SETTINGS: dict[str, Any] = {"policy_kwargs": SMALL_NETWORKS, "batch_size": 128, "learning_rate": 1e-3, "seed": 0}


def make_model(algo_class: type[OfflineAlgorithm], env: Env | str | None, dataset: Any, **settings: Any) -> Any:
    """
    ``algo_class("MlpPolicy", env, dataset=dataset)`` with FAST_SETTINGS; ``settings`` replace them, except
    ``policy_kwargs``, which is merged over the small networks (so a test can add one policy argument).
    """
    policy_kwargs = {**FAST_SETTINGS["policy_kwargs"], **settings.pop("policy_kwargs", {})}
    settings = {**FAST_SETTINGS, **settings, "policy_kwargs": policy_kwargs}
    return algo_class("MlpPolicy", env, dataset=dataset, **settings)


@dataclass(frozen=True)
class AlgorithmCase:
    """
    One algorithm, or one variant of it, in the shared suite.

    :param id: the case's test id
    :param algo_class: the algorithm
    :param kwargs: constructor arguments beyond FAST_SETTINGS: what makes it learn the good/bad task in 1500 steps
    :param losses: the names it logs as ``train/<name>`` at every gradient step (learning rates aside)
    :param clones_the_data: it imitates the dataset, so on the good/bad task it must not beat it
    """

    id: str
    algo_class: type[OfflineAlgorithm]
    kwargs: dict[str, Any] = field(default_factory=dict)
    losses: tuple[str, ...] = ()
    clones_the_data: bool = False

    def make(self, env: Env | str | None, dataset: Any, **settings: Any) -> Any:
        """The case's model: FAST_SETTINGS, then the case's kwargs, then ``settings``."""
        return make_model(self.algo_class, env, dataset, **{**self.kwargs, **settings})

    @property
    def chunked(self) -> bool:
        """Whether it denoises and executes action chunks (Section 4.3): its data needs episodes of H steps."""
        return self.kwargs.get("chunk_size", 1) > 1

    @property
    def is_diffusion(self) -> bool:
        return issubclass(self.algo_class.policy_aliases["MlpPolicy"], DiffusionPolicy)

    @property
    def decays_actor_lr(self) -> bool:
        """Whether the algorithm has the cosine decay of the actor's learning rate (IQL, IDQL, DiffusionBC)."""
        return "actor_lr_decay_steps" in self.constructor_arguments

    @property
    def constructor_arguments(self) -> set[str]:
        return set(inspect.signature(self.algo_class.__init__).parameters)


IQL_LOSSES = ("value_loss", "critic_loss")
# IDQL's policy is plain behaviour cloning, and so is DiffusionBC: at 1e-3 their samples are still blurry after
# 1500 steps; at 3e-3 with a constant rate (the cosine decay is meant for runs of millions of steps) they are sharp.
BEHAVIOUR_CLONING = {"learning_rate": 3e-3, "actor_lr_decay": False}
# Q-gradient methods: a large eta drives actions past the good ones, where the critic keeps rising towards the
# corner of the box; the original papers tune eta per dataset (0.005 to 4.5). The EMA actor starts at once and
# moves every other update, so that the short runs of the suite save, load and resume a moving EMA and its schedule.
Q_GRADIENT = {"learning_rate": 3e-3, "eta": 0.05, "step_start_ema": 2, "update_ema_every": 2}
EDP_CHAIN = {"n_diffusion_steps": 5, "beta_schedule": "vp"}
# H = 3 actions per chunk, 2 of them executed before replanning: predict's state then holds a half-used chunk.
CHUNKS = {"chunk_size": 3, "n_action_steps": 2}
COQL_LOSSES = (*IQL_LOSSES, "consistency_loss", "actor_loss", "mean_advantage_weight")
IDQL_LOSSES = (*IQL_LOSSES, "actor_loss")
DIFFUSION_QL_LOSSES = ("critic_loss", "actor_loss", "bc_loss", "q_loss")
AWR_LOSSES = (*IQL_LOSSES, "actor_loss", "mean_advantage_weight")

ALGORITHM_CASES = [
    AlgorithmCase("coql", CoQL, {}, COQL_LOSSES),
    # The paper's "No Consistent Critic" ablation: the advantage weights use Q itself on the noisy actions.
    AlgorithmCase("coql-no-consistent-critic", CoQL, {"use_consistent_critic": False}, AWR_LOSSES),
    AlgorithmCase("coql-chunked", CoQL, CHUNKS, COQL_LOSSES),
    # Eq. 11's weight on the data's action noised to t - 1 (beyond the paper), in chunks too: the windows' actions.
    AlgorithmCase("coql-forward-weights", CoQL, {"weighted_action": "forward", **CHUNKS}, COQL_LOSSES),
    AlgorithmCase("idql", IDQL, BEHAVIOUR_CLONING, IDQL_LOSSES),
    AlgorithmCase("idql-chunked", IDQL, {**BEHAVIOUR_CLONING, **CHUNKS}, IDQL_LOSSES),
    AlgorithmCase("iql", IQL, {}, AWR_LOSSES),
    AlgorithmCase("diffusion_ql", DiffusionQL, Q_GRADIENT, DIFFUSION_QL_LOSSES),
    AlgorithmCase("edp-td3bc", EDP, {**Q_GRADIENT, **EDP_CHAIN}, DIFFUSION_QL_LOSSES),
    # EDP's IQL variant (the denoising loss plus AWR on log N(a; a^_0, I)) learns the toy task slower at 1e-3.
    AlgorithmCase("edp-iql", EDP, {"policy_improvement": "iql", **EDP_CHAIN, "learning_rate": 5e-3}, AWR_LOSSES),
    AlgorithmCase("diffusion_bc", DiffusionBC, BEHAVIOUR_CLONING, ("actor_loss",), clones_the_data=True),
    AlgorithmCase("diffusion_bc-chunked", DiffusionBC, {**BEHAVIOUR_CLONING, **CHUNKS}, ("actor_loss",), True),
]


def cases(
    *, chunked: bool | None = None, diffusion: bool | None = None, decays_actor_lr: bool | None = None
) -> list[Any]:
    """The cases with these properties (None: either), as pytest params named by their ids."""
    selected = [
        case
        for case in ALGORITHM_CASES
        if chunked in (None, case.chunked)
        and diffusion in (None, case.is_diffusion)
        and decays_actor_lr in (None, case.decays_actor_lr)
    ]
    return [pytest.param(case, id=case.id) for case in selected]


def assert_same_rollout(actual, expected, state=None, n_calls: int = 4) -> None:
    """
    ``n_calls`` predicts of both models from ``state``, alternating deterministic and stochastic, are equal: the
    actions, and for chunked models the queued chunk each returns (replanning when its actions are spent).
    """
    expected_state = actual_state = state
    for call in range(n_calls):
        deterministic = call % 2 == 0
        expected_action, expected_state = expected.predict(OBSERVATIONS, expected_state, deterministic=deterministic)
        actual_action, actual_state = actual.predict(OBSERVATIONS, actual_state, deterministic=deterministic)
        np.testing.assert_array_equal(actual_action, expected_action)
        assert (actual_state is None) == (expected_state is None)
        if expected_state is not None:
            for actual_part, expected_part in zip(actual_state, expected_state, strict=True):
                np.testing.assert_array_equal(actual_part, expected_part)


class CallCounter:
    """Counts forward calls of a module and the rows they evaluate."""

    def __init__(self, module: th.nn.Module, row_dim: int = 0):
        self.calls = 0
        self.rows = 0
        self.row_dim = row_dim
        module.register_forward_hook(self._count)

    def _count(self, _module, inputs, _output) -> None:
        self.calls += 1
        self.rows += inputs[0].shape[self.row_dim]
