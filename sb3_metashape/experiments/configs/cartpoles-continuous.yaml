# Continuous CartPoles (paper section 5.5): meta-train on the discrete CartPoles, meta-test DDPG agents from scratch
# on the same tasks with one continuous action in [-1, 1] (force = 10 a), shaped by each method's potential.
# Shaping-only case. Each scale's block is merged into `defaults`; values not in the paper are our choices.
defaults:
  distribution: {pole_length_range: [0.25, 5.0]}
  meta:
    learning_rate: 0.001
    inner_learning_rate: 0.01
    meta_batch_size: 10
    n_steps: 3
    exploration_fraction: 0.5
    exploration_final_eps: 0.05
  rainbow: {learning_rate: 0.001, v_min: -10.0, v_max: 110.0}
  test:
    agent:                    # the same DDPG for every method; train_freq, action_noise and policy_kwargs
      learning_rate: 0.001    # from docs/results/tuning/cartpoles-continuous/TUNING.md
      learning_starts: 200
      train_freq: 1
      gradient_steps: 1
      batch_size: 64
      buffer_size: 50000
      action_noise: 0.5       # std of Gaussian exploration noise on the action in [-1, 1] (SB3's default is none)
      policy_kwargs: {net_arch: [64, 64]}   # SB3's default [400, 300] did not learn 4.2 m poles
  stats: {bootstrap_reps: 2000}

smoke:
  distribution: {max_episode_steps: 100}
  split: {n_train: 6, n_test: 2}
  meta: {total_timesteps: 600, meta_batch_size: 3, steps_per_task: 20, gradient_steps: 2, batch_size: 16,
         buffer_size: 1000, target_update_interval: 200}
  test:
    agent: {learning_starts: 50, train_freq: 2, batch_size: 32, buffer_size: 2000}
    total_gradient_steps: 60
    eval_interval: 20
    n_eval_episodes: 1
  stats: {bootstrap_reps: 200}
  gates:                      # what must hold before this scale can rank methods (docs/experiments.md#gates)
    shaping:                  # stock DDPG learns the raw task within the horizon: final return >= 80% of 100
      - {name: no_shaping_learns, method: no_shaping, metric: final_return, at_least: 80, share: 0.5}

small:                        # all methods, 5 seeds; 3 test tasks per seed, as 12000-step DDPG runs cost ~1 min each
  distribution: {max_episode_steps: 200}
  split: {n_train: 50, n_test: 3}
  meta: {total_timesteps: 20000, steps_per_task: 100, gradient_steps: 25, batch_size: 32, buffer_size: 5000,
         target_update_interval: 1000}
  test:
    total_gradient_steps: 12000  # the tuning horizon (TUNING.md): the chosen agent's median reaches 80% of 200 at 9000
    eval_interval: 1000
    n_eval_episodes: 3
  gates:                      # what must hold before this scale can rank methods (docs/experiments.md#gates)
    shaping:                  # stock DDPG learns the raw task within the horizon: final return >= 80% of 200
      - {name: no_shaping_learns, method: no_shaping, metric: final_return, at_least: 160, share: 0.5}
  tune:                       # sb3-metashape tune (docs/tuning.md): NO SHAPING (DDPG) on meta-training tasks only
    grid:                     # 2 candidates over test.agent; 8 jobs. The network was fixed first by the same grid
      policy_kwargs: [{net_arch: [64, 64]}]   # with [400, 300] too at 8000 steps (docs/tuning.md)
      action_noise: [0.3, 0.5]
    seeds: [0, 1]
    tasks_per_seed: 2
    total_gradient_steps: 12000
    eval_interval: 1000

paper:                        # as cartpoles.yaml's paper block: the same meta-training (the same jobs, with its
                              # --meta-out; a test keeps the two in step), 200-step episodes, 8 tasks
  distribution: {max_episode_steps: 200}
  split: {n_train: 500, n_test: 8}
  meta: {total_timesteps: 400000, steps_per_task: 200, gradient_steps: 50, batch_size: 32, buffer_size: 10000,
         target_update_interval: 2000}
  method_meta:                # the inner step sizes tuned on the discrete CartPoles, whose meta-training this is
    ours: {inner_learning_rate: 0.0003}   # (cartpoles.yaml's paper.method_meta:
    mddqn: {inner_learning_rate: 0.0001}  # docs/results/paper/tuning/cartpoles-shaping-<name>-meta/TUNING.md)
  test:
    total_gradient_steps: 10000
    eval_interval: 500
    n_eval_episodes: 10
    shaping_agents:           # each method's own DDPG settings, over test.agent, chosen by
                              # sb3-metashape tune --method <name> --case shaping --scale paper:
                              # docs/results/paper/tuning/cartpoles-continuous-shaping-<name>/TUNING.md
      no_shaping: {learning_rate: 0.001, action_noise: 0.5}
      ours: {learning_rate: 0.001, action_noise: 0.5}
      naive_averaging: {learning_rate: 0.001, action_noise: 0.5}
      mddqn: {learning_rate: 0.001, action_noise: 0.3}
      rainbow_naive_averaging: {learning_rate: 0.001, action_noise: 0.5}
  stats: {bootstrap_reps: 10000}
  gates:                      # what must hold before this scale can rank methods (docs/experiments.md#gates)
    shaping:                  # stock DDPG learns the raw task within the horizon: final return >= 80% of 200
      - {name: no_shaping_learns, method: no_shaping, metric: final_return, at_least: 160, share: 0.5}
  tune:                       # sb3-metashape tune --method <name> --case shaping: each method's own DDPG settings
    grid:                     # over test.agent, on 4 held-out tasks, the sweep's horizon (docs/tuning.md)
      learning_rate: [0.0003, 0.001]
      action_noise: [0.3, 0.5]
    seeds: [0, 1]
    tasks_per_seed: 2
