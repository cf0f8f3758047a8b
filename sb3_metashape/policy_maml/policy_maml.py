"""``PolicyMAML``: the POLICY-BASED MAML baseline, MAML-RL of Finn, Abbeel and Levine (2017), on a task distribution."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecEnv
from torch.func import functional_call, vmap

from sb3_metashape.policy_maml.maml_rl import MetaObjective, PGBatch, adapted_params, trpo_step
from sb3_metashape.policy_maml.policies import CnnPolicy, MlpPolicy, PolicyLogits
from sb3_metashape.tasks.base import Task, TaskSampler

__all__ = ["PolicyMAML"]

SelfPolicyMAML = TypeVar("SelfPolicyMAML", bound="PolicyMAML")
Params = dict[str, th.Tensor]


class PolicyMAML(OnPolicyAlgorithm):
    """POLICY-BASED MAML (MAML-RL): a stochastic policy meta-trained so that one policy-gradient step on a new task's
    own trajectories adapts it.

    Each iteration samples ``meta_batch_size`` tasks and, in each task ``i``:

    1. samples ``steps_per_task // 2`` env steps with theta (the *pre-update* trajectories);
    2. takes the inner step ``phi_i = theta - alpha grad L_i^PG(theta)``, one REINFORCE-with-baseline step on them
       (:func:`~sb3_metashape.policy_maml.maml_rl.inner_step`);
    3. samples the remaining env steps with ``phi_i`` (the *post-update* trajectories).

    Then it takes ``gradient_steps`` TRPO steps on ``mean_i surrogate(phi_i(theta))`` over the post-update
    trajectories, through the inner step (:class:`~sb3_metashape.policy_maml.maml_rl.MetaObjective`): the
    surrogate's ratios are to the policies that sampled the data, and each step has its own trust region
    ``mean_i KL(pi_{phi_i(theta_k)} || pi_{phi_i(theta)}) <= target_kl`` around the current ``theta_k``. MAML-RL takes
    one such step per batch; each TRPO step counts as one update here, so that the collection and the update count
    per iteration are those of :class:`~sb3_metashape.MetaDQN` with the same arguments.

    The advantages are GAE with ``gae_lambda`` (1: Monte-Carlo returns minus the baseline), normalised per task and
    batch as in MAML-RL. Their baseline is the policy's value head, fitted to the returns of all sampled
    trajectories by one Adam step (``learning_rate``) per update; MAML-RL fits a linear baseline per task instead.
    Meta-testing takes the same policy-gradient step on the new task (:class:`~sb3_metashape.meta_test.PolicyGradient`).

    .. code-block:: python

        from sb3_metashape.policy_maml import PolicyMAML
        from sb3_metashape.tasks import CartPoles

        train, test = CartPoles().split(50, 5, seed=0)
        model = PolicyMAML("MlpPolicy", train, seed=0).learn(20_000)
        model.save("policy_maml")

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"`` or an :class:`~stable_baselines3.common.policies.ActorCriticPolicy`
    :param task_sampler: the meta-training tasks (a distribution or a split of one)
    :param learning_rate: Adam step size of the value head (the baseline)
    :param inner_learning_rate: step size alpha of the inner policy-gradient step
    :param meta_batch_size: tasks per iteration
    :param steps_per_task: env steps in each task per iteration, half before and half after the inner step
    :param gradient_steps: TRPO steps (updates) per iteration
    :param gamma: discount; defaults to the task sampler's
    :param gae_lambda: GAE's lambda for the advantages
    :param target_kl: the trust region's bound on the mean KL
    :param cg_max_steps: conjugate-gradient iterations of a TRPO step
    :param cg_damping: damping of the Fisher-vector products
    :param line_search_shrinking_factor: step shrink factor of the line search
    :param line_search_max_iter: line-search tries
    :param first_order: no gradient through the inner step
    :param stats_window_size: episodes averaged for ``rollout/`` logs
    :param tensorboard_log: tensorboard folder (None: off)
    :param policy_kwargs: policy arguments; the task sampler's ``policy_kwargs`` are the defaults, and the actor and
        the critic do not share a features extractor
    :param verbose: 0 silent, 1 logs per iteration
    :param seed: seed of everything (tasks drawn, networks, actions)
    :param device: torch device
    :param env: ignored (the envs come from ``task_sampler``); accepted because SB3's ``load`` passes it
    :param _init_setup_model: build the networks now
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    policy: ActorCriticPolicy
    #: a module learned beside the actor (NORML's advantage, LIRPG-META's reward), saved with the policy; its only path
    #: to the objective is the inner step, so ``first_order`` is refused
    learned_module: ClassVar[str | None] = None

    def __init__(
        self,
        policy: str | type[ActorCriticPolicy],
        task_sampler: TaskSampler | None = None,
        learning_rate: float | Schedule = 1e-3,
        inner_learning_rate: float = 0.1,
        meta_batch_size: int = 10,
        steps_per_task: int = 100,
        gradient_steps: int = 1,
        gamma: float | None = None,
        gae_lambda: float = 1.0,
        target_kl: float = 0.01,
        cg_max_steps: int = 10,
        cg_damping: float = 1e-5,
        line_search_shrinking_factor: float = 0.8,
        line_search_max_iter: int = 15,
        first_order: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        env: GymEnv | None = None,
        _init_setup_model: bool = True,
    ) -> None:
        if first_order and self.learned_module is not None:
            raise ValueError(f"{type(self).__name__}'s {self.learned_module} reaches the objective only through the "
                             "inner step: first_order would leave it without a gradient")
        venv = None
        if task_sampler is not None:
            if meta_batch_size < 1 or steps_per_task < 2 or gradient_steps < 1:
                raise ValueError("meta_batch_size and gradient_steps must be >= 1 and steps_per_task >= 2")
            gamma = task_sampler.gamma if gamma is None else gamma
            if (policy_kwargs or {}).get("share_features_extractor"):
                raise ValueError("the actor and the critic must not share a features extractor: the value head's Adam "
                                 "step would move the actor outside TRPO's trust region")
            policy_kwargs = {**task_sampler.policy_kwargs, **(policy_kwargs or {}), "share_features_extractor": False}
            venv = task_sampler.make_vec_env(task_sampler.sample(meta_batch_size, seed=0))
        self.task_sampler = task_sampler
        self.inner_learning_rate = inner_learning_rate
        self.meta_batch_size = meta_batch_size
        self.steps_per_task = steps_per_task
        self.gradient_steps = gradient_steps
        self.target_kl = target_kl
        self.cg_max_steps = cg_max_steps
        self.cg_damping = cg_damping
        self.line_search_shrinking_factor = line_search_shrinking_factor
        self.line_search_max_iter = line_search_max_iter
        self.first_order = first_order
        self.meta_iterations = 0
        self.algorithm = type(self).__name__  # saved in the zip: what common.saved.saved_algorithm() reads
        self._task_rng = np.random.default_rng(seed)
        super().__init__(
            policy,
            venv if venv is not None else env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            n_steps=steps_per_task // 2,
            gamma=0.99 if gamma is None else gamma,
            gae_lambda=gae_lambda,
            ent_coef=0.0,
            vf_coef=1.0,
            max_grad_norm=float("inf"),
            use_sde=False,
            sde_sample_freq=-1,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
            supported_action_spaces=(spaces.Discrete,),
        )
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        self.actor = PolicyLogits(self.policy)

    # --- collection ---------------------------------------------------------------------------------------------
    def _rollout(self, env: VecEnv, n_steps: int, logits_fn: Callable[[th.Tensor], th.Tensor],
                 callback: BaseCallback) -> tuple[RolloutBuffer, np.ndarray] | None:
        """``n_steps`` steps of every env from a reset, actions sampled from ``logits_fn``, into a fresh
        :class:`RolloutBuffer` with GAE advantages, and the next observation of every step (the terminal one where an
        episode ended), shaped like the buffer's; ``None`` when a callback stopped training."""
        buffer = RolloutBuffer(n_steps, self.observation_space, self.action_space, device=self.device,
                               gamma=self.gamma, gae_lambda=self.gae_lambda, n_envs=env.num_envs)
        next_observations = np.zeros_like(buffer.observations)
        obs = env.reset()
        starts = np.ones(env.num_envs, dtype=bool)
        for step in range(n_steps):
            with th.no_grad():
                obs_tensor = self.policy.obs_to_tensor(obs)[0]
                distribution = th.distributions.Categorical(logits=logits_fn(obs_tensor))
                actions = distribution.sample()
                values = self.policy.predict_values(obs_tensor)
            new_obs, rewards, dones, infos = env.step(actions.cpu().numpy())
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return None
            self._update_info_buffer(infos, dones)
            next_observations[step] = new_obs
            for idx, done in enumerate(dones):
                if done and "terminal_observation" in infos[idx]:
                    next_observations[step, idx] = infos[idx]["terminal_observation"]
                if done and infos[idx].get("TimeLimit.truncated", False) and "terminal_observation" in infos[idx]:
                    # a time limit is not a termination: bootstrap (as SB3 does)
                    with th.no_grad():
                        terminal = self.policy.obs_to_tensor(infos[idx]["terminal_observation"])[0]
                        rewards[idx] += self.gamma * float(self.policy.predict_values(terminal)[0])
            buffer.add(obs, actions.cpu().numpy().reshape(-1, 1), rewards, starts, values,
                       distribution.log_prob(actions))
            obs, starts = new_obs, dones
        with th.no_grad():
            buffer.compute_returns_and_advantage(self.policy.predict_values(self.policy.obs_to_tensor(obs)[0]), starts)
        return buffer, next_observations

    def _by_task(self, x: np.ndarray) -> th.Tensor:
        """A rollout array ``(steps, envs, ...)`` as a tensor by env (task): ``(envs, steps, ...)``."""
        return th.as_tensor(x.swapaxes(0, 1), device=self.device)

    def _task_batches(self, buffer: RolloutBuffer) -> PGBatch:
        """The trajectories in ``buffer`` stacked by env (task), leading dim K, with their GAE advantages normalised
        per task (zero mean, unit standard deviation, as MAML-RL does)."""
        advantages = self._by_task(buffer.advantages)
        advantages = (advantages - advantages.mean(1, keepdim=True)) / (advantages.std(1, keepdim=True) + 1e-8)
        return PGBatch(self._by_task(buffer.observations), self._by_task(buffer.actions[..., 0]).long(), advantages)

    def _inner_inputs(self, buffer: RolloutBuffer, next_observations: th.Tensor) -> tuple[th.Tensor, ...]:
        """What :meth:`inner_advantages` reads besides the batch, stacked by task (here: nothing)."""
        return ()

    def inner_advantages(self, params: Params, batch: PGBatch, *inputs: th.Tensor) -> th.Tensor:
        """The advantages of one task's inner step from the meta-parameters ``params`` (here: the batch's own,
        from the task's rewards)."""
        return batch.advantages

    def _adapted_logits(self, adapted: Params) -> Callable[[th.Tensor], th.Tensor]:
        """Logits of env ``i``'s observation under its own adapted parameters (``adapted`` stacked by env)."""

        def one(params: Params, observation: th.Tensor) -> th.Tensor:
            return functional_call(self.actor, params, (observation.unsqueeze(0),)).squeeze(0)

        return lambda observations: vmap(one)(adapted, observations)

    # --- training -------------------------------------------------------------------------------------------
    def learn(self: SelfPolicyMAML, total_timesteps: int, callback: MaybeCallback = None, log_interval: int = 1,
              tb_log_name: str | None = None, reset_num_timesteps: bool = True,
              progress_bar: bool = False) -> SelfPolicyMAML:
        """Meta-train for ``total_timesteps`` env steps (all tasks together), one iteration at a time.

        :param total_timesteps: env interactions; iterations = total / (meta_batch_size * steps_per_task)
        :param callback: SB3 callback(s), called at every env step
        :param log_interval: iterations between log dumps
        :param tb_log_name: tensorboard run name (default: the class's name)
        :param reset_num_timesteps: start counting from 0
        :param progress_bar: show a progress bar
        """
        assert self.task_sampler is not None, "a model loaded without its task sampler cannot learn"
        if self.env is None:  # loaded from a file: any env of the right spaces, the iterations bring their own
            self.env = self._wrap_env(self.task_sampler.make_vec_env(self.task_sampler.sample(self.meta_batch_size,
                                                                                             seed=0)), verbose=0)
        total_timesteps, callback = self._setup_learn(total_timesteps, callback, reset_num_timesteps,
                                                      tb_log_name or type(self).__name__, progress_bar)
        callback.on_training_start(locals(), globals())
        while self.num_timesteps < total_timesteps:
            if not self._iteration(self.task_sampler.sample(self.meta_batch_size, self._task_rng), callback):
                break
            self.meta_iterations += 1
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            self.logger.record("time/meta_iterations", self.meta_iterations)
            if log_interval and self.meta_iterations % log_interval == 0:
                self.dump_logs(self.meta_iterations)
        callback.on_training_end()
        return self

    def _iteration(self, tasks: list[Task], callback: BaseCallback) -> bool:
        """One meta-iteration on ``tasks``; ``False`` when a callback stopped training."""
        if self.env is not None:
            self.env.close()
        self.env = self._wrap_env(self.task_sampler.make_vec_env(tasks), verbose=0)  # type: ignore[union-attr]
        self.env.seed(int(self._task_rng.integers(2**31 - 1)))
        pre = self._rollout(self.env, self.n_steps, self.actor, callback)
        if pre is None:
            return False
        pre_next = self._by_task(pre[1])
        inner, inputs = self._task_batches(pre[0]), self._inner_inputs(pre[0], pre_next)
        params = self._meta_parameters()
        with th.no_grad():  # the inner step of collection reads the advantages that the objective's does
            advantages = vmap(lambda batch, extra: self.inner_advantages(params, PGBatch(*batch), *extra),
                              randomness="same")(tuple(inner), inputs)
        inner = inner._replace(advantages=advantages)
        adapted = adapted_params(self.actor, dict(self.actor.named_parameters()), inner, self.inner_learning_rate)
        post = self._rollout(self.env, self.steps_per_task - self.n_steps, self._adapted_logits(adapted), callback)
        if post is None:
            return False
        objective = MetaObjective(self.actor, inner, self._task_batches(post[0]), self.inner_learning_rate,
                                  self.first_order, self.inner_advantages, inputs)
        self._train(objective, [pre[0], post[0]])
        return True

    def _meta_parameters(self) -> dict[str, th.nn.Parameter]:
        """What the TRPO step moves: the actor's parameters."""
        return dict(self.actor.named_parameters())

    def _train(self, objective: MetaObjective, buffers: list[RolloutBuffer]) -> None:
        """``gradient_steps`` TRPO steps on ``objective``, each with an Adam step of the value head on the sampled
        returns."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        observations = th.cat([th.as_tensor(b.observations.reshape(-1, *self.observation_space.shape),
                                            device=self.device) for b in buffers])
        returns = th.cat([th.as_tensor(b.returns.reshape(-1), device=self.device) for b in buffers])
        stats, value_losses = [], []
        for _ in range(self.gradient_steps):
            params = self._meta_parameters()
            objective.set_anchor(params)
            new, step = trpo_step(objective, params, self.target_kl, self.cg_damping, self.cg_max_steps,
                                  self.line_search_shrinking_factor, self.line_search_max_iter)
            with th.no_grad():
                for name, value in new.items():
                    params[name].copy_(value)
            value_loss = (self.policy.predict_values(observations).flatten() - returns).square().mean()
            self.policy.optimizer.zero_grad()
            value_loss.backward()
            self.policy.optimizer.step()
            stats.append(step)
            value_losses.append(value_loss.item())
        self._n_updates += self.gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/surrogate_before", float(np.mean([s.loss_before for s in stats])))
        self.logger.record("train/surrogate_after", float(np.mean([s.loss_after for s in stats])))
        self.logger.record("train/kl", float(np.mean([s.kl for s in stats])))
        self.logger.record("train/kl_to_data", objective.kl_to_data(self._meta_parameters()))
        self.logger.record("train/accepted", float(np.mean([s.accepted for s in stats])))
        self.logger.record("train/value_loss", float(np.mean(value_losses)))

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        return [*state_dicts, *([self.learned_module] if self.learned_module else [])], tensors

    def _excluded_save_params(self) -> list[str]:
        # the actor is rebuilt from the policy on load; the learned module is saved as a state dict
        return [*super()._excluded_save_params(), "actor", *([self.learned_module] if self.learned_module else [])]

    def train(self) -> None:
        raise NotImplementedError("PolicyMAML trains inside learn(): each iteration samples its own tasks")
