"""Critics shared by the algorithms: the IQL state value V(s) and the twin Q(s, a) fused into one batched
ensemble."""

import math

import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from sb3_coql.common.torch_layers import FLAX_LAYER_NORM_EPS

# torch's clip_grad_norm_ divides by norm + 1e-6, so a zero gradient stays zero.
CLIP_EPS = 1e-6


class EnsembleLinear(nn.Module):
    """
    ``n_members`` independent linear layers evaluated in one batched matrix product.

    Input (n_members, batch, in_features), output (n_members, batch, out_features); member i computes
    ``x[i] @ weight[i] + bias[i]``. Each member is initialised as ``nn.Linear`` would be (uniform in
    +-1/sqrt(in_features) for weights and biases).

    :param n_members: number of independent layers
    :param in_features: size of each input sample
    :param out_features: size of each output sample
    """

    def __init__(self, n_members: int, in_features: int, out_features: int):
        super().__init__()
        self.n_members = n_members
        self.in_features = in_features
        self.out_features = out_features
        # Stored as (in, out) per member, the layout baddbmm takes without a transpose.
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(th.empty(n_members, 1, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1 / math.sqrt(self.in_features)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, inputs: th.Tensor) -> th.Tensor:
        return th.baddbmm(self.bias, inputs, self.weight)

    def extra_repr(self) -> str:
        return f"n_members={self.n_members}, in_features={self.in_features}, out_features={self.out_features}"


class EnsembleCritic(nn.Module):
    """
    ``n_critics`` Q-networks Q_i(s, a) (the clipped double-Q critics of TD3 and IQL) fused into one ensemble:
    every layer runs all the critics in one batched matrix product, so the twins cost one pass instead of
    ``n_critics`` and the optimizer and the Polyak update see one tensor per layer instead of one per critic.

    Each critic is the MLP ``[features, action] -> net_arch -> 1`` that SB3's ``ContinuousCritic`` builds,
    with the same activation after every hidden layer, and it keeps its own weights. ``forward`` keeps SB3's
    API: a tuple with one (batch, 1) tensor per critic.

    :param features_dim: size of the (already normalised, flat) observation features
    :param action_dim: size of the (flattened) action or action chunk
    :param net_arch: hidden layer sizes of each critic
    :param activation_fn: activation after every hidden layer
    :param n_critics: number of Q-networks
    """

    def __init__(
        self,
        features_dim: int,
        action_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module],
        n_critics: int = 2,
    ):
        super().__init__()
        if n_critics < 1:
            raise ValueError(f"n_critics must be at least 1, got {n_critics}")
        self.n_critics = n_critics
        layers: list[nn.Module] = []
        input_dim = features_dim + action_dim
        for hidden in net_arch:
            layers += [EnsembleLinear(n_critics, input_dim, hidden), activation_fn()]
            input_dim = hidden
        layers.append(EnsembleLinear(n_critics, input_dim, 1))
        self.q_networks = nn.Sequential(*layers)
        self.optimizer: th.optim.Optimizer | None = None

    def q_values(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q_i(s, a) of every critic, stacked: shape (n_critics, batch, 1)."""
        inputs = th.cat([features, actions], dim=-1)
        return self.q_networks(inputs.expand(self.n_critics, *inputs.shape))

    def forward(self, features: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """One (batch, 1) tensor per critic, as SB3's ``ContinuousCritic``."""
        return tuple(self.q_values(features, actions).unbind(dim=0))

    def set_training_mode(self, mode: bool) -> None:
        """Put the critics in training or evaluation mode, as SB3's ``BaseModel.set_training_mode``."""
        self.train(mode)


def twin_q_min(critic: EnsembleCritic, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """min_i Q_i(s, a): the clipped double-Q estimate every algorithm here acts on, shape (batch, 1)."""
    return critic.q_values(features, actions).min(dim=0).values


def clip_grad_norm_per_critic_(critic: EnsembleCritic, max_norm: float) -> th.Tensor:
    """
    Clip the gradient of each critic of the ensemble to norm ``max_norm`` on its own, as ``clip_grad_norm_`` would
    clip ``n_critics`` separate networks (EDP's code clips qf1 and qf2 each with its own optimizer,
    diffusion/dql.py:125-134 and :162-167); one clip over the fused tensors would clip the twins' joint norm.

    :return: each critic's gradient norm before clipping, shape (n_critics,)
    """
    # Every tensor of the ensemble has the critic index as its first dimension.
    gradients = [parameter.grad for parameter in critic.parameters() if parameter.grad is not None]
    norms = th.stack([gradient.flatten(start_dim=1).pow(2).sum(dim=1) for gradient in gradients]).sum(dim=0).sqrt()
    scale = (max_norm / (norms + CLIP_EPS)).clamp(max=1.0)
    for gradient in gradients:
        gradient.mul_(scale.view(-1, *([1] * (gradient.dim() - 1))))
    return norms


def critic_gradient_step(critic: EnsembleCritic, loss: th.Tensor, max_grad_norm: float | None = None) -> None:
    """
    One step of ``critic.optimizer`` on ``loss``, each critic's gradient clipped to ``max_grad_norm`` on its own
    (:func:`clip_grad_norm_per_critic_`; None: no clipping).
    """
    assert critic.optimizer is not None
    critic.optimizer.zero_grad()
    loss.backward()
    if max_grad_norm is not None:
        clip_grad_norm_per_critic_(critic, max_grad_norm)
    critic.optimizer.step()


class ValueNetwork(nn.Module):
    """
    V_psi(s), trained as an expectile of Q over the dataset's actions (Eq. 6).

    :param features_dim: size of the (flat) observation features
    :param net_arch: hidden layer sizes
    :param activation_fn: activation after every hidden layer
    :param layer_norm: a LayerNorm of the input features before the first layer, as IDQL's V (jaxrl5/networks/mlp.py:
        34-35 with ``use_layer_norm``); it normalises each observation across its own features, so it needs at
        least 3 of them (over 2 it keeps only their order, over 1 nothing)
    """

    def __init__(
        self, features_dim: int, net_arch: list[int], activation_fn: type[nn.Module], layer_norm: bool = False
    ):
        super().__init__()
        if layer_norm and features_dim < 3:
            raise ValueError(
                f"A LayerNorm over {features_dim} observation feature(s) leaves V "
                f"{'a constant' if features_dim == 1 else 'only their order'}: it normalises each observation across "
                "its own features. Fix: value_layer_norm=False for observations of fewer than 3 dimensions."
            )
        self.layer_norm = layer_norm
        input_layers = [nn.LayerNorm(features_dim, eps=FLAX_LAYER_NORM_EPS)] if layer_norm else []
        self.net = nn.Sequential(*input_layers, *create_mlp(features_dim, 1, net_arch, activation_fn))

    def forward(self, features: th.Tensor) -> th.Tensor:
        return self.net(features)
