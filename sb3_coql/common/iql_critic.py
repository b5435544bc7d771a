"""The IQL critic update (Kostrikov et al. 2022) that CoQL, IDQL, IQL and EDP's IQL variant share."""

import torch as th
from stable_baselines3.common.utils import polyak_update

from sb3_coql.common.critics import critic_gradient_step, twin_q_min
from sb3_coql.common.losses import critic_loss, value_loss
from sb3_coql.common.policies import OfflinePolicy
from sb3_coql.common.type_aliases import TrainingBatch
from sb3_coql.common.utils import gradient_step


def train_iql_value(
    policy: OfflinePolicy, batch: TrainingBatch, expectile: float, max_grad_norm: float | None = None
) -> float:
    """
    One IQL step for V (Eq. 6): V(s) towards the ``expectile`` of the target twin Q over the dataset's actions.

    :param max_grad_norm: clip V's gradient norm to this value (EDP clips every network); None: no clipping
    :return: the value loss of this step
    """
    with th.no_grad():
        target_q = twin_q_min(policy.critic_target, batch.features, batch.actions)
    loss = value_loss(target_q, policy.value_net(batch.features), expectile)  # Eq. 6
    gradient_step(policy.value_net.optimizer, loss, max_grad_norm)
    return loss.item()


def train_iql_q(policy: OfflinePolicy, batch: TrainingBatch, tau: float, max_grad_norm: float | None = None) -> float:
    """
    One IQL step for Q towards ``returns + bootstrap_discounts * V(s')`` (Eq. 7; Eq. 12 for chunks), then the Polyak
    update of the target critic with rate ``tau``.

    :param max_grad_norm: clip each twin's gradient norm to this value on its own (EDP); None: no clipping
    :return: the critic loss of this step
    """
    with th.no_grad():
        target = batch.returns + batch.bootstrap_discounts * policy.value_net(batch.next_features)
    loss = critic_loss(policy.critic(batch.features, batch.actions), target)  # Eq. 7
    critic_gradient_step(policy.critic, loss, max_grad_norm)
    polyak_update(policy.critic.parameters(), policy.critic_target.parameters(), tau)
    return loss.item()


def train_iql_critic(policy: OfflinePolicy, batch: TrainingBatch, expectile: float, tau: float) -> dict[str, float]:
    """
    One IQL step for V (Eq. 6), then for Q (Eq. 7) and the target critic. No action outside the dataset is scored.
    IQL's and EDP's code put their actor step between the two (:func:`train_iql_value`, :func:`train_iql_q`).

    :return: the value and critic losses of this step
    """
    return {
        "value_loss": train_iql_value(policy, batch, expectile),
        "critic_loss": train_iql_q(policy, batch, tau),
    }
