"""Prioritized n-step replay (Schaul et al. 2016, proportional variant) for Rainbow."""

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize


class PrioritizedReplayBufferSamples(NamedTuple):
    """
    A prioritized n-step minibatch: the fields of SB3's ``ReplayBufferSamples`` plus the importance weights
    and the buffer indices to pass back to :meth:`PrioritizedReplayBuffer.update_priorities`.
    """

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor
    weights: th.Tensor
    indices: np.ndarray


class SumTree:
    """
    Complete binary tree over ``capacity`` non-negative leaves where each inner node holds the sum of its
    children: O(log n) updates and prefix-sum search, vectorised over batches of leaves with NumPy.

    Nodes are stored in one array: the root at 1, the children of node ``k`` at ``2k`` and ``2k + 1``,
    leaf ``i`` at ``n_leaves + i`` (``n_leaves`` is ``capacity`` rounded up to a power of two; padding leaves stay 0).

    :param capacity: Number of leaves
    """

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.n_leaves = 1 << (capacity - 1).bit_length()
        self.nodes = np.zeros(2 * self.n_leaves, dtype=np.float64)

    @property
    def total(self) -> float:
        """Sum of all leaves."""
        return float(self.nodes[1])

    def __getitem__(self, leaves: np.ndarray) -> np.ndarray:
        return self.nodes[self.n_leaves + leaves]

    def update(self, leaves: np.ndarray, values: np.ndarray | float) -> None:
        """
        Set leaf values and recompute the sums on their paths to the root.

        :param leaves: Leaf indices, in ``[0, capacity)``
        :param values: New values (non-negative), broadcastable to ``leaves``
        """
        nodes = self.n_leaves + np.asarray(leaves)
        self.nodes[nodes] = values
        nodes = np.unique(nodes // 2)
        # All nodes of one step are on the same level, so the loop ends when the root (node 1) is done
        while nodes[0] >= 1:
            self.nodes[nodes] = self.nodes[2 * nodes] + self.nodes[2 * nodes + 1]
            nodes = np.unique(nodes // 2)

    def find(self, prefix_sums: np.ndarray) -> np.ndarray:
        """
        For each ``s`` in ``prefix_sums`` (in ``[0, total)``), the leaf ``i`` with
        ``sum(leaves[:i]) <= s < sum(leaves[:i + 1])``: leaf ``i`` is hit with probability ``leaves[i] / total``
        when ``s`` is uniform.

        :param prefix_sums: Query values
        :return: Leaf indices
        """
        remainder = np.asarray(prefix_sums, dtype=np.float64).copy()
        nodes = np.ones(remainder.shape, dtype=np.int64)
        while nodes[0] < self.n_leaves:
            left = 2 * nodes
            go_right = remainder >= self.nodes[left]
            remainder = np.where(go_right, remainder - self.nodes[left], remainder)
            nodes = left + go_right
        return nodes - self.n_leaves


class PrioritizedReplayBuffer(ReplayBuffer):
    """
    Proportional prioritized replay with n-step returns, for ``n_envs >= 1``.

    Transition ``i`` (one ``(pos, env)`` slot) is sampled with probability ``P(i) = p_i^alpha / sum_k p_k^alpha``
    (stratified: one draw per equal-mass segment), where ``p_i = error_i + eps`` is its last reported error and
    new transitions get the largest ``p`` seen so far. The importance weights are
    ``w_i = (N P(i))^-beta / max_j w_j`` (``N`` stored transitions, max over the minibatch).

    The n-step return is the one of SB3's ``NStepReplayBuffer``: ``R = sum_{k<m} gamma^k r_{t+k}`` with ``m <= n_steps``
    cut at the first termination or timeout, returned with ``discounts = gamma^m`` and ``dones`` = 1 only for a
    true termination (a timeout bootstraps when ``handle_timeout_termination``). The newest transition of each env
    is treated as a timeout so that no return runs into older (overwritten) data.

    :param buffer_size: Max number of transitions in the buffer (over all envs)
    :param observation_space: Observation space
    :param action_space: Action space
    :param device: PyTorch device
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Not supported
    :param handle_timeout_termination: Handle timeout termination (due to timelimit)
        separately and treat the task as infinite horizon task.
    :param n_steps: Number of steps of the n-step return
    :param gamma: Discount factor
    :param alpha: Prioritization exponent (0: uniform sampling)
    :param eps: Constant added to the errors so that every transition keeps a non-zero probability
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        n_steps: int = 3,
        gamma: float = 0.99,
        alpha: float = 0.5,
        eps: float = 1e-6,
    ):
        if optimize_memory_usage:
            raise NotImplementedError("PrioritizedReplayBuffer doesn't support optimize_memory_usage=True")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            handle_timeout_termination=handle_timeout_termination,
        )
        assert n_steps >= 1, "n_steps must be >= 1"
        self.n_steps = n_steps
        self.gamma = gamma
        self.alpha = alpha
        self.eps = eps
        self.max_priority = 1.0
        self.priorities = SumTree(self.buffer_size * self.n_envs)

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        new_indices = self.pos * self.n_envs + np.arange(self.n_envs)
        super().add(obs, next_obs, action, reward, done, infos)
        self.priorities.update(new_indices, self.max_priority**self.alpha)

    def n_transitions(self) -> int:
        """:return: Number of stored transitions over all envs (``N`` of the importance weights)"""
        return self.size() * self.n_envs

    def sample(  # type: ignore[override]
        self, batch_size: int, env: VecNormalize | None = None, beta: float = 1.0
    ) -> PrioritizedReplayBufferSamples:
        """
        Sample a prioritized minibatch.

        :param batch_size: Number of transitions to sample
        :param env: Associated VecEnv to normalize the observations/rewards when sampling
        :param beta: Importance-sampling exponent (1: full correction of the sampling bias)
        :return: Minibatch with importance weights (shape ``(batch_size, 1)``) and buffer indices
        """
        total = self.priorities.total
        segment_starts = np.arange(batch_size) * (total / batch_size)
        prefix_sums = segment_starts + np.random.uniform(0.0, total / batch_size, size=batch_size)
        indices = self.priorities.find(np.minimum(prefix_sums, np.nextafter(total, 0.0)))
        # Rounding may land past the last stored slot (leaves there are 0 and empty ones are at the end)
        indices = np.minimum(indices, self.n_transitions() - 1)

        probabilities = self.priorities[indices] / total
        weights = (self.n_transitions() * probabilities) ** -beta
        weights = (weights / weights.max()).astype(np.float32)

        samples = self._get_n_step_samples(indices // self.n_envs, indices % self.n_envs, env)
        return PrioritizedReplayBufferSamples(*samples, weights=self.to_torch(weights[:, None]), indices=indices)

    def update_priorities(self, indices: np.ndarray, errors: np.ndarray) -> None:
        """
        Set the priorities ``(error + eps)^alpha`` of sampled transitions.

        :param indices: Buffer indices, as returned in ``PrioritizedReplayBufferSamples.indices``
        :param errors: Non-negative errors (e.g. the per-sample loss) of those transitions
        """
        priorities = np.asarray(errors, dtype=np.float64) + self.eps
        self.priorities.update(indices, priorities**self.alpha)
        self.max_priority = max(self.max_priority, float(priorities.max()))

    def _get_n_step_samples(
        self, batch_inds: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None = None
    ) -> tuple[th.Tensor, ...]:
        """
        n-step transitions starting at ``(batch_inds, env_indices)``.

        :param batch_inds: Time indices in the buffer
        :param env_indices: Env indices
        :param env: Associated VecEnv to normalize the observations/rewards
        :return: ``(observations, actions, next_observations, dones, rewards, discounts)``
        """
        # Mark the newest transition as truncated (unless done) so returns never cross into overwritten data
        newest = self.pos - 1
        original_timeouts = self.timeouts[newest].copy()
        self.timeouts[newest] = np.logical_or(original_timeouts, np.logical_not(self.dones[newest]))

        steps = np.arange(self.n_steps)[None, :]
        seq_inds = (batch_inds[:, None] + steps) % self.buffer_size  # [batch, n_steps]
        seq_envs = env_indices[:, None]
        rewards_seq = self._normalize_reward(self.rewards[seq_inds, seq_envs], env)
        done_or_timeout = np.logical_or(self.dones[seq_inds, seq_envs], self.timeouts[seq_inds, seq_envs])

        # Number of steps m: up to and including the first done/timeout, else n_steps
        last_step = np.where(done_or_timeout.any(axis=1), done_or_timeout.argmax(axis=1), self.n_steps - 1)
        in_return = steps <= last_step[:, None]
        n_step_returns = (rewards_seq * self.gamma ** steps.astype(np.float32) * in_return).sum(axis=1, keepdims=True)
        discounts = (self.gamma ** in_return.sum(axis=1, keepdims=True)).astype(np.float32)

        last_inds = (batch_inds + last_step) % self.buffer_size
        next_obs = self._normalize_obs(self.next_observations[last_inds, env_indices], env)
        terminations = self.dones[last_inds, env_indices] * (1.0 - self.timeouts[last_inds, env_indices])

        self.timeouts[newest] = original_timeouts

        obs = self._normalize_obs(self.observations[batch_inds, env_indices], env)
        return (
            self.to_torch(obs),
            self.to_torch(self.actions[batch_inds, env_indices]),
            self.to_torch(next_obs),
            self.to_torch(terminations[:, None].astype(np.float32)),
            self.to_torch(n_step_returns.astype(np.float32)),
            self.to_torch(discounts),
        )
