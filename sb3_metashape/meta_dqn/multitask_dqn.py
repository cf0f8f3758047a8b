"""``MultiTaskDQN``: the machinery every DQN-style meta-training method shares.

Each iteration samples a batch of tasks from a :class:`~sb3_metashape.tasks.TaskSampler`, steps them together in one
VecEnv (one batched forward per step, SB3's ``collect_rollouts``), stores the data in :class:`TaskReplayBuffers`, and
hands the update to the subclass: :class:`~sb3_metashape.MetaDQN` (MAML, eq. 8/9) or
:class:`~sb3_metashape.NaiveAveragingDQN` (one shared buffer, plain Q-learning). Same collection, same counts; only
the update differs.
"""

from __future__ import annotations

import io
import pickle
import random
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples, Schedule
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.dqn import DQN

from sb3_metashape.common.files import atomic_write_bytes
from sb3_metashape.meta_dqn.maml import TDBatch, double_dqn_targets
from sb3_metashape.meta_dqn.policies import CnnPolicy, MD3QNPolicy, MlpPolicy
from sb3_metashape.shaping.prior import Prior
from sb3_metashape.meta_dqn.buffers import TaskReplayBuffers
from sb3_metashape.tasks.base import Task, TaskSampler, TaskSet

__all__ = ["MultiTaskDQN", "CheckpointError"]

SelfMultiTaskDQN = TypeVar("SelfMultiTaskDQN", bound="MultiTaskDQN")
_CHECKPOINT_FORMAT = "sb3_metashape.checkpoint/1"


class CheckpointError(ValueError):
    """A file that is not a readable checkpoint of this algorithm."""


class MultiTaskDQN(DQN):
    """DQN-style training over a task distribution (base class; subclasses define :meth:`train`).

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"`` or an :class:`~sb3_metashape.meta_dqn.policies.MD3QNPolicy` subclass
    :param task_sampler: the meta-training tasks (a distribution or a split of one)
    :param learning_rate: Adam step size of the update of theta (the paper's beta for MetaDQN)
    :param buffer_size: replay capacity of each task's buffer (transitions)
    :param learning_starts: env steps of uniformly random actions before learning
    :param batch_size: transitions per task per batch
    :param tau: target-network soft update coefficient (1 = hard update)
    :param gamma: discount; defaults to the task sampler's
    :param meta_batch_size: tasks per iteration (paper: 10)
    :param steps_per_task: env steps collected in each task of an iteration
    :param gradient_steps: updates of theta per iteration
    :param n_steps: multi-step return length
    :param target_update_interval: env steps between target-network updates
    :param exploration_fraction: fraction of training over which epsilon decays
    :param exploration_initial_eps: initial epsilon
    :param exploration_final_eps: final epsilon
    :param huber: Huber instead of the paper's squared TD loss
    :param max_grad_norm: gradient clipping of the update of theta
    :param stats_window_size: episodes averaged for ``rollout/`` logs
    :param tensorboard_log: tensorboard folder (None: off)
    :param policy_kwargs: policy arguments; the task sampler's ``policy_kwargs`` are the defaults
    :param verbose: 0 silent, 1 logs per iteration, 2 debug
    :param seed: seed of everything (tasks drawn, networks, exploration)
    :param device: torch device
    :param env: ignored (the envs come from ``task_sampler``); accepted because SB3's ``load`` passes it
    :param _init_setup_model: build the networks now
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    policy: MD3QNPolicy
    replay_buffer: TaskReplayBuffers
    #: one replay buffer for all tasks (naive averaging) instead of one per task
    shared_buffer: ClassVar[bool] = False

    def __init__(
        self,
        policy: str | type[MD3QNPolicy],
        task_sampler: TaskSampler | None = None,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 10_000,
        learning_starts: int = 0,
        batch_size: int = 32,
        tau: float = 1.0,
        gamma: float | None = None,
        meta_batch_size: int = 10,
        steps_per_task: int = 50,
        gradient_steps: int = 10,
        n_steps: int = 3,
        target_update_interval: int = 2_000,
        exploration_fraction: float = 0.3,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        huber: bool = False,
        max_grad_norm: float = 10.0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        env: GymEnv | None = None,
        _init_setup_model: bool = True,
    ) -> None:
        venv = None
        if task_sampler is not None:
            if meta_batch_size < 1 or steps_per_task < 1 or gradient_steps < 0:
                raise ValueError("meta_batch_size and steps_per_task must be >= 1 and gradient_steps >= 0")
            gamma = task_sampler.gamma if gamma is None else gamma
            policy_kwargs = {**task_sampler.policy_kwargs, **(policy_kwargs or {})}
            venv = self._batch_env(task_sampler, task_sampler.sample(meta_batch_size, seed=0))
        self.task_sampler = task_sampler
        self.meta_batch_size = meta_batch_size
        self.steps_per_task = steps_per_task
        self.huber = huber
        self.meta_iterations = 0
        self.algorithm = type(self).__name__  # saved in the zip: what common.saved.saved_algorithm() reads
        self._task_rng = np.random.default_rng(seed)
        self._meta_batch: list[Task] = []
        super().__init__(
            policy,
            venv if venv is not None else env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=0.99 if gamma is None else gamma,
            train_freq=(steps_per_task, "step"),
            gradient_steps=gradient_steps,
            replay_buffer_class=TaskReplayBuffers,
            replay_buffer_kwargs={"n_steps": n_steps, "shared": self.shared_buffer,
                                  "n_tasks": len(task_sampler) if isinstance(task_sampler, TaskSet) else None},
            n_steps=1,  # n-step returns live in TaskReplayBuffers
            target_update_interval=target_update_interval,
            exploration_fraction=exploration_fraction,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            max_grad_norm=max_grad_norm,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.multi_step = n_steps
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        self.replay_buffer_kwargs["gamma"] = self.gamma
        super()._setup_model()

    # --- collection ---------------------------------------------------------------------------------------
    def _batch_env(self, sampler: TaskSampler, tasks: list[Task]) -> VecEnv:
        return self._wrap_env(sampler.make_vec_env(tasks), verbose=0)

    def _start_iteration(self) -> None:
        """Sample this iteration's tasks, step them in one fresh VecEnv, route their data to their buffers."""
        assert self.task_sampler is not None, "a model loaded without its task sampler cannot learn"
        tasks = self.task_sampler.sample(self.meta_batch_size, self._task_rng)
        if self.env is not None:
            self.env.close()
        self.env = self._batch_env(self.task_sampler, tasks)
        self.env.seed(int(self._task_rng.integers(2**31 - 1)))
        self._last_obs = self.env.reset()  # type: ignore[assignment]
        self._last_episode_starts = np.ones((self.env.num_envs,), dtype=bool)
        self.replay_buffer.set_tasks([task.task_id for task in tasks])
        self._meta_batch = tasks

    def predict(self, observation: np.ndarray | dict[str, np.ndarray], state: tuple[np.ndarray, ...] | None = None,
                episode_start: np.ndarray | None = None,
                deterministic: bool = False) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Greedy action of ``Q_theta``, epsilon-greedy (drawn per env) unless ``deterministic``."""
        actions, state = self.policy.predict(observation, state, episode_start, deterministic)
        if not deterministic and self.exploration_rate > 0 and self.policy.is_vectorized_observation(observation):
            explore = np.random.rand(len(actions)) < self.exploration_rate
            actions[explore] = np.random.randint(int(self.action_space.n), size=int(explore.sum()))
        return actions, state

    def learn(
        self: SelfMultiTaskDQN,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        checkpoint_path: str | Path | None = None,
        checkpoint_interval: int = 10,
    ) -> SelfMultiTaskDQN:
        """Train for ``total_timesteps`` env steps (all tasks together), one iteration at a time.

        :param total_timesteps: env interactions; iterations = total / (meta_batch_size * steps_per_task)
        :param callback: SB3 callback(s)
        :param log_interval: iterations between log dumps
        :param tb_log_name: tensorboard run name
        :param reset_num_timesteps: start counting from 0 (False: continue, e.g. after :meth:`load_checkpoint`,
            with ``total_timesteps`` the steps *left*, as in SB3)
        :param progress_bar: show a progress bar
        :param checkpoint_path: write a resumable checkpoint there every ``checkpoint_interval`` iterations
        :param checkpoint_interval: iterations between checkpoints
        """
        if self.env is None:  # loaded from a file: any env of the right spaces, the iterations bring their own
            assert self.task_sampler is not None, "a model loaded without its task sampler cannot learn"
            self.env = self._batch_env(self.task_sampler, self.task_sampler.sample(self.meta_batch_size, seed=0))
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name or type(self).__name__, progress_bar
        )
        callback.on_training_start(locals(), globals())
        while self.num_timesteps < total_timesteps:
            self._start_iteration()
            rollout = self.collect_rollouts(self.env, callback=callback, train_freq=self.train_freq,
                                            replay_buffer=self.replay_buffer,  # type: ignore[arg-type]
                                            learning_starts=self.learning_starts)
            self.replay_buffer.end_collection()
            if not rollout.continue_training:
                break
            if self.num_timesteps > self.learning_starts and self.gradient_steps > 0:
                self.train(self.gradient_steps, self.batch_size)
            self.meta_iterations += 1
            self.logger.record("time/meta_iterations", self.meta_iterations)
            if log_interval and self.meta_iterations % log_interval == 0:
                self.dump_logs()
            if checkpoint_path is not None and self.meta_iterations % checkpoint_interval == 0:
                self.save_checkpoint(checkpoint_path)
        callback.on_training_end()
        return self

    # --- the update (what subclasses vary) -----------------------------------------------------------------
    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        raise NotImplementedError

    def _td_batches(self, samples: ReplayBufferSamples, n_batches: int) -> TDBatch:
        """``samples`` as ``n_batches`` equal TD batches stacked along a leading dim (views, no copy), with fixed
        multi-step double-DQN targets (one forward pass of each network for all of them)."""
        with th.no_grad():
            targets = double_dqn_targets(
                self.q_net(samples.next_observations),
                self.q_net_target(samples.next_observations),
                samples.rewards.flatten(),
                samples.dones.flatten(),
                samples.discounts.flatten(),
            )
        rows = (samples.observations, samples.actions.flatten().long(), targets)
        return TDBatch(*(x.view(n_batches, -1, *x.shape[1:]) for x in rows))

    def _apply_gradient(self, loss: th.Tensor) -> None:
        """One optimizer step of the online network on the gradient of ``loss``, with gradient clipping."""
        self.policy.optimizer.zero_grad()
        loss.backward()
        th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
        self.policy.optimizer.step()

    # --- what the run produces -----------------------------------------------------------------------------
    def prior(self) -> Prior:
        """The learned potential ``V_theta`` (features extractor + V head, observation space, gamma, metadata)."""
        features_extractor, value_head = self.q_net.prior_modules()
        raw_space = self.task_sampler.observation_space if self.task_sampler is not None else self.observation_space
        return Prior(
            features_extractor,
            value_head,
            raw_space,
            self.gamma,
            normalize_images=self.policy.normalize_images,
            transpose_images=raw_space.shape != self.observation_space.shape,
            metadata={
                "algorithm": type(self).__name__,
                "task_distribution": repr(self.task_sampler),
                "num_timesteps": self.num_timesteps,
                "meta_iterations": self.meta_iterations,
                "config": self._config(),
            },
        )

    def save_prior(self, path: str | Path) -> Prior:
        """Write :meth:`prior` to ``path`` (atomically) and return it."""
        prior = self.prior()
        prior.save(path)
        return prior

    def _config(self) -> dict[str, Any]:
        keys = ("meta_batch_size", "steps_per_task", "gradient_steps", "batch_size", "buffer_size", "multi_step",
                "target_update_interval", "exploration_fraction", "exploration_final_eps", "huber", "seed")
        config = {key: getattr(self, key) for key in keys}
        config["learning_rate"] = self.learning_rate if isinstance(self.learning_rate, float) else "schedule"
        return config

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_meta_batch"]

    def save_checkpoint(self, path: str | Path) -> None:
        """Write everything needed to continue exactly (model, replay buffers, random states), atomically."""
        model = io.BytesIO()
        self.save(model)
        payload = {
            "format": _CHECKPOINT_FORMAT,
            "algorithm": type(self).__name__,
            "model": model.getvalue(),
            "replay_buffer": self.replay_buffer,
            "random_states": (np.random.get_state(), th.get_rng_state(), random.getstate()),
        }
        atomic_write_bytes(path, pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL))

    @classmethod
    def load_checkpoint(cls: type[SelfMultiTaskDQN], path: str | Path,
                        device: th.device | str = "auto") -> SelfMultiTaskDQN:
        """Restore a :meth:`save_checkpoint` file; continue with ``learn(steps_left, reset_num_timesteps=False)``."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no checkpoint at {path}")
        try:
            with open(path, "rb") as handle:
                payload = pickle.load(handle)
        except Exception as exc:
            raise CheckpointError(f"{path} is not a readable checkpoint (corrupt or truncated?): {exc}") from exc
        if not isinstance(payload, dict) or payload.get("format") != _CHECKPOINT_FORMAT:
            raise CheckpointError(f"{path} is not an sb3-metashape checkpoint")
        if payload["algorithm"] != cls.__name__:
            raise CheckpointError(f"{path} is a {payload['algorithm']} checkpoint, not {cls.__name__}")
        model = cls.load(io.BytesIO(payload["model"]), device=device)
        model.replay_buffer = payload["replay_buffer"]
        np_state, torch_state, py_state = payload["random_states"]
        np.random.set_state(np_state)
        th.set_rng_state(torch_state)
        random.setstate(py_state)
        return model

