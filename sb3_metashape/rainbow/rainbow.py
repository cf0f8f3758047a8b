"""Rainbow (Hessel et al. 2018) as a Stable-Baselines3 off-policy algorithm."""

import warnings
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, RolloutReturn, Schedule, TrainFreq
from stable_baselines3.common.utils import LinearSchedule, get_parameters_by_name, polyak_update
from stable_baselines3.common.vec_env import VecEnv

from sb3_metashape.rainbow.buffers import PrioritizedReplayBuffer
from sb3_metashape.rainbow.policies import CnnPolicy, MlpPolicy, RainbowNetwork, RainbowPolicy

SelfRainbow = TypeVar("SelfRainbow", bound="Rainbow")


def categorical_projection(
    next_probs: th.Tensor, rewards: th.Tensor, dones: th.Tensor, discounts: th.Tensor, support: th.Tensor
) -> th.Tensor:
    """
    C51 projection of the n-step Bellman target distribution onto the fixed support.

    Each atom ``z_j`` of the next-state distribution moves to ``Tz_j = clip(R + (1 - done) gamma^m z_j, v_min, v_max)``
    and its mass ``p_j`` is split between the two neighbouring atoms in proportion to proximity:
    ``m_i = sum_j clip(1 - |Tz_j - z_i| / dz, 0, 1) p_j`` (``dz`` the atom spacing).

    :param next_probs: Next-state distribution ``p_j``, shape ``(batch, n_atoms)``
    :param rewards: n-step returns ``R``, shape ``(batch, 1)``
    :param dones: 1 for a true termination, shape ``(batch, 1)``
    :param discounts: Bootstrap discounts ``gamma^m``, shape ``(batch, 1)``
    :param support: Atoms ``z``, shape ``(n_atoms,)``, evenly spaced
    :return: Projected target distribution ``m``, shape ``(batch, n_atoms)``
    """
    delta_z = support[1] - support[0]
    target_atoms = (rewards + (1.0 - dones) * discounts * support).clamp(support[0], support[-1])  # (batch, n_atoms_j)
    # Weight of target atom j on support atom i: (batch, n_atoms_i, n_atoms_j)
    proximity = (1.0 - (target_atoms[:, None, :] - support[None, :, None]).abs() / delta_z).clamp(0.0, 1.0)
    return (proximity * next_probs[:, None, :]).sum(dim=2)


class Rainbow(OffPolicyAlgorithm):
    """
    Rainbow: distributional (C51) double DQN with a dueling noisy network, prioritized replay and n-step returns.
    Paper: https://arxiv.org/abs/1710.02298

    Default hyper-parameters are set for small control tasks (they learn CartPole-v1 in 50k steps);
    the paper's Atari values are ``learning_rate=6.25e-5``, ``buffer_size=1_000_000``, ``learning_starts=80_000``,
    ``batch_size=32``, ``target_update_interval=8_000``, ``v_min=-10``, ``v_max=10`` with ``CnnPolicy``.

    :param policy: The policy model to use (MlpPolicy, CnnPolicy, ...)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: The learning rate, it can be a function of the current progress remaining (from 1 to 0)
    :param buffer_size: size of the replay buffer
    :param learning_starts: how many steps of the model to collect transitions for before learning starts
    :param batch_size: Minibatch size for each gradient update
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1) default 1 for hard update
    :param gamma: the discount factor
    :param train_freq: Update the model every ``train_freq`` steps. Alternatively pass a tuple of frequency and unit
        like ``(5, "step")`` or ``(2, "episode")``.
    :param gradient_steps: How many gradient steps to do after each rollout (``-1``: as many as env steps)
    :param replay_buffer_class: Replay buffer class, a subclass of :class:`PrioritizedReplayBuffer`
        (``None``: :class:`PrioritizedReplayBuffer`). ``n_steps``, ``gamma``, ``per_alpha`` and ``per_eps`` are
        passed to it (they take precedence over ``replay_buffer_kwargs``).
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation
        (e.g. ``handle_timeout_termination``).
    :param n_steps: Number of steps of the multi-step return
    :param n_atoms: Number of atoms of the categorical return distribution
    :param v_min: Smallest atom of the support
    :param v_max: Largest atom of the support (the support should cover the discounted returns of the task)
    :param per_alpha: Prioritization exponent (0: uniform replay)
    :param per_beta_initial: Initial importance-sampling exponent, annealed linearly to 1 over training
    :param per_eps: Constant added to the priorities
    :param target_update_interval: update the target network every ``target_update_interval`` environment steps.
    :param exploration_fraction: fraction of entire training period over which the exploration rate is reduced
    :param exploration_initial_eps: initial value of random action probability
        (``None``: 0 with noisy networks, 1 otherwise)
    :param exploration_final_eps: final value of random action probability
        (``None``: 0 with noisy networks, 0.01 otherwise)
    :param max_grad_norm: The maximum value for the gradient clipping (if None, no clipping)
    :param stats_window_size: Window size for the rollout logging, specifying the number of episodes to average
        the reported success rate, mean episode length, and mean reward over
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
        (``net_arch``, ``head_arch``, ``noisy``, ``sigma_0``, ...), see :class:`RainbowPolicy`
    :param verbose: the verbosity level: 0 no output, 1 info, 2 debug
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
    }
    exploration_schedule: Schedule
    beta_schedule: Schedule
    q_net: RainbowNetwork
    q_net_target: RainbowNetwork
    policy: RainbowPolicy
    replay_buffer: PrioritizedReplayBuffer

    def __init__(
        self,
        policy: str | type[RainbowPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 1_000_000,
        learning_starts: int = 1_000,
        batch_size: int = 64,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 4,
        gradient_steps: int = 1,
        replay_buffer_class: type[PrioritizedReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        n_steps: int = 3,
        n_atoms: int = 51,
        v_min: float = -100.0,
        v_max: float = 100.0,
        per_alpha: float = 0.5,
        per_beta_initial: float = 0.4,
        per_eps: float = 1e-6,
        target_update_interval: int = 500,
        exploration_fraction: float = 0.1,
        exploration_initial_eps: float | None = None,
        exploration_final_eps: float | None = None,
        max_grad_norm: float | None = 10.0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            gradient_steps,
            action_noise=None,
            replay_buffer_class=replay_buffer_class or PrioritizedReplayBuffer,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=False,
            n_steps=n_steps,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Discrete,),
            support_multi_env=True,
        )
        self.per_alpha = per_alpha
        self.per_beta_initial = per_beta_initial
        self.per_eps = per_eps
        # Copy, not update: the caller's dict is left untouched
        self.policy_kwargs = {**self.policy_kwargs, "n_atoms": n_atoms, "v_min": v_min, "v_max": v_max}
        self.target_update_interval = target_update_interval
        self.exploration_fraction = exploration_fraction
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.max_grad_norm = max_grad_norm
        # For updating the target network with multiple envs:
        self._n_calls = 0
        # "epsilon" for the epsilon-greedy exploration
        self.exploration_rate = 0.0

        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        assert self.replay_buffer_class is not None and issubclass(self.replay_buffer_class, PrioritizedReplayBuffer), (
            f"Rainbow needs a PrioritizedReplayBuffer (subclass), got {self.replay_buffer_class}"
        )
        # The algorithm's attributes are the single source of these buffer parameters (also after `load(..., n_steps=)`)
        buffer_params = dict(n_steps=self.n_steps, gamma=self.gamma, alpha=self.per_alpha, eps=self.per_eps)
        self.replay_buffer_kwargs = {**self.replay_buffer_kwargs, **buffer_params}
        with warnings.catch_warnings():
            # SB3 warns that `n_steps` is ignored with a custom buffer class: it is passed just above
            warnings.filterwarnings("ignore", message="`n_steps=")
            super()._setup_model()
        self._create_aliases()
        # Copy running stats, see https://github.com/DLR-RM/stable-baselines3/issues/996
        self.batch_norm_stats = get_parameters_by_name(self.q_net, ["running_"])
        self.batch_norm_stats_target = get_parameters_by_name(self.q_net_target, ["running_"])

        noisy = self.q_net.noisy
        if self.exploration_initial_eps is None:
            self.exploration_initial_eps = 0.0 if noisy else 1.0
        if self.exploration_final_eps is None:
            self.exploration_final_eps = 0.0 if noisy else 0.01
        self.exploration_schedule = LinearSchedule(
            self.exploration_initial_eps, self.exploration_final_eps, self.exploration_fraction
        )
        self.beta_schedule = LinearSchedule(self.per_beta_initial, 1.0, 1.0)

        if self.n_envs > 1 and self.n_envs > self.target_update_interval:
            warnings.warn(
                "The number of environments used is greater than the target network "
                f"update interval ({self.n_envs} > {self.target_update_interval}), "
                "therefore the target network will be updated after each call to env.step() "
                f"which corresponds to {self.n_envs} steps."
            )

    def _create_aliases(self) -> None:
        self.q_net = self.policy.q_net
        self.q_net_target = self.policy.q_net_target

    def _on_step(self) -> None:
        """
        Update the exploration rate and target network if needed.
        This method is called in ``collect_rollouts()`` after each step in the environment.
        """
        self._n_calls += 1
        # Account for multiple environments: each call to step() corresponds to n_envs transitions
        if self._n_calls % max(self.target_update_interval // self.n_envs, 1) == 0:
            polyak_update(self.q_net.parameters(), self.q_net_target.parameters(), self.tau)
            # Copy running stats, see https://github.com/DLR-RM/stable-baselines3/issues/996
            polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
        self.logger.record("rollout/exploration_rate", self.exploration_rate)

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: ReplayBuffer,
        action_noise: ActionNoise | None = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        # Act with a fresh noise sample of the online network for each rollout
        self.policy.reset_noise()
        return super().collect_rollouts(
            env, callback, train_freq, replay_buffer, action_noise, learning_starts, log_interval
        )

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        beta = self.beta_schedule(self._current_progress_remaining)
        support = self.q_net.support
        batch = th.arange(batch_size, device=self.device)

        losses = []
        for _ in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env, beta=beta)
            # Independent noise samples for the online and the target network at every update
            self.q_net.reset_noise()
            self.q_net_target.reset_noise()

            with th.no_grad():
                # Double DQN: greedy next action from the online network, its distribution from the target network
                next_actions = self.q_net.q_values(replay_data.next_observations).argmax(dim=1)
                next_probs = self.q_net_target(replay_data.next_observations)[batch, next_actions].exp()
                target_probs = categorical_projection(
                    next_probs, replay_data.rewards, replay_data.dones, replay_data.discounts, support
                )

            log_probs = self.q_net(replay_data.observations)[batch, replay_data.actions.long().flatten()]
            # KL(target || prediction) per sample: its gradient is the cross-entropy's, its value the priority
            kl_divergence = (th.special.xlogy(target_probs, target_probs) - target_probs * log_probs).sum(dim=1)
            loss = (replay_data.weights.flatten() * kl_divergence).mean()
            losses.append(loss.item())

            self.policy.optimizer.zero_grad()
            loss.backward()
            if self.max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()

            errors = kl_divergence.detach().clamp(min=0.0).cpu().numpy()
            self.replay_buffer.update_priorities(replay_data.indices, errors)

        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
        self.logger.record("train/per_beta", beta)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Get the policy action from an observation.

        ``deterministic=True``: greedy action of the mean (noise-free) network.
        ``deterministic=False``: greedy action of the current noisy network, or a random action with
        probability ``exploration_rate``.

        :param observation: the input observation
        :param state: The last hidden states (can be None, used in recurrent policies)
        :param episode_start: The last masks (can be None, used in recurrent policies)
        :param deterministic: Whether or not to return deterministic actions.
        :return: the model's action and the next hidden state (used in recurrent policies)
        """
        if not deterministic and np.random.rand() < self.exploration_rate:
            if self.policy.is_vectorized_observation(observation):
                n_batch = observation.shape[0]  # type: ignore[union-attr]
                action = np.array([self.action_space.sample() for _ in range(n_batch)])
            else:
                action = np.array(self.action_space.sample())
        else:
            action, state = self.policy.predict(observation, state, episode_start, deterministic)
        return action, state

    def potential(self, observations: np.ndarray) -> np.ndarray:
        """
        Shaping potential ``Phi(s) = max_a E[Z(s, a)]`` of the online mean network, see :meth:`RainbowPolicy.value`.

        :param observations: Observation batch as the policy sees it (after any ``VecNormalize``),
            shape ``(n, *obs_shape)``; a single observation gives ``n = 1``
        :return: Potentials, shape ``(n,)``
        """
        obs_tensor, _ = self.policy.obs_to_tensor(observations)
        with th.no_grad():
            return self.policy.value(obs_tensor).cpu().numpy()

    def learn(
        self: SelfRainbow,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "Rainbow",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfRainbow:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "q_net", "q_net_target"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []
