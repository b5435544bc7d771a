"""Action chunking (Section 4.3): the H-step targets of the chunk critic (Eq. 12) and the per-env queue of
a chosen chunk's remaining actions that ``predict`` carries in SB3's recurrent ``state``."""

import numpy as np
import torch as th

# predict's state for chunked policies: the remaining actions of every env's chunk, left-aligned, shape
# (n_envs, H, action_dim) in the policy's [-1, 1] units, and how many of them are still to be executed (n_envs,).
ChunkState = tuple[np.ndarray, np.ndarray]


def resolve_n_action_steps(chunk_size: int, n_action_steps: int | None) -> int:
    """k, the actions executed from each chunk before replanning: all H of them unless 1 <= k <= H is given."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be at least 1, got {chunk_size}")
    if n_action_steps is None:
        return chunk_size
    if not 1 <= n_action_steps <= chunk_size:
        raise ValueError(f"n_action_steps must lie in [1, chunk_size={chunk_size}], got {n_action_steps}")
    return n_action_steps


def discounted_chunk_returns(rewards: th.Tensor, gamma: float) -> th.Tensor:
    """sum_{j<H} gamma^j r_{i+j} of every window of rewards (batch, H), shape (batch, 1)  (Eq. 12)."""
    discounts = gamma ** th.arange(rewards.shape[1], device=rewards.device, dtype=rewards.dtype)
    return (rewards * discounts).sum(dim=1, keepdim=True)


def chunk_bootstrap_discounts(dones: th.Tensor, gamma: float, horizon: int) -> th.Tensor:
    """gamma^H (1 - done): a window that ends on a termination does not bootstrap from V(s_{i+H})  (Eq. 12)."""
    return gamma**horizon * (1 - dones)


def empty_chunk_state(n_envs: int, horizon: int, action_dim: int) -> ChunkState:
    """No env has actions left: the next call plans a chunk for every env."""
    return np.zeros((n_envs, horizon, action_dim), np.float32), np.zeros(n_envs, np.int64)


def copy_chunk_state(
    state: ChunkState | None, n_envs: int, horizon: int, action_dim: int, episode_start: np.ndarray | None
) -> ChunkState:
    """A private copy of ``state`` (the caller's stays valid, e.g. to replay it), with new episodes emptied."""
    if state is None:
        return empty_chunk_state(n_envs, horizon, action_dim)
    queue, remaining = np.array(state[0], np.float32), np.array(state[1], np.int64).reshape(-1)
    if queue.shape != (n_envs, horizon, action_dim) or remaining.shape != (n_envs,):
        raise ValueError(
            f"state must be predict's (actions of shape {(n_envs, horizon, action_dim)}, counts of shape "
            f"{(n_envs,)}) for {n_envs} observations, got shapes {queue.shape} and {remaining.shape}"
        )
    if episode_start is not None:
        # A new episode must not finish the previous episode's chunk.
        remaining[np.asarray(episode_start, bool).reshape(-1)] = 0
    return queue, remaining


def pop_next_actions(queue: np.ndarray, remaining: np.ndarray) -> tuple[np.ndarray, ChunkState]:
    """The first queued action of every env (n_envs, action_dim), and the queue shifted by one."""
    actions = queue[:, 0].copy()
    shifted = np.zeros_like(queue)
    shifted[:, :-1] = queue[:, 1:]
    return actions, (shifted, remaining - 1)


def most_coherent_candidates(candidates: th.Tensor, tails: th.Tensor, n_keep: int) -> th.Tensor:
    """
    The ``n_keep`` candidate chunks whose first actions are closest to the previous chunk's unexecuted ones:
    backward coherence (Bidirectional Decoding, Liu et al. 2024), so that a replan keeps the mode being executed
    instead of switching between modes the critic cannot tell apart (e.g. the two slits of the navigation task).

    :param candidates: flat candidate chunks, shape (batch, N, H * action_dim), in [-1, 1]
    :param tails: the previous chunk's H - k actions not executed, shape (batch, H - k, action_dim), which the new
        chunk's first H - k actions replace
    :param n_keep: how many candidates to keep per observation, 1 <= n_keep <= N
    :return: the kept candidates, shape (batch, n_keep, H * action_dim), closest first
    """
    overlap = tails.flatten(1)
    distances = (candidates[..., : overlap.shape[1]] - overlap[:, None]).pow(2).sum(dim=-1)
    index = distances.topk(n_keep, dim=1, largest=False).indices
    return th.gather(candidates, 1, index.unsqueeze(-1).expand(-1, -1, candidates.shape[-1]))
