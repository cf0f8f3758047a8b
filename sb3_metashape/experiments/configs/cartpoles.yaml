# CartPoles (paper section 5.1): CartPole-v1 with the FULL pole length drawn from [0.25, 5.00]; mD3QN = MLP 32-32.
# Each scale's block is merged into `defaults` (nested mappings key by key). Values the paper's main text does not
# give (steps per task, update counts, meta-test budget) are our choices; they are the same for every method.
defaults:
  distribution: {pole_length_range: [0.25, 5.0]}
  meta:                       # MultiTaskDQN / MetaDQN (Alg. 1); every meta-trained method gets the same counts
    learning_rate: 0.001      # the outer step size beta
    inner_learning_rate: 0.01 # alpha of eq. 8 (MetaDQN only)
    meta_batch_size: 10       # paper: 10 tasks per meta-iteration
    n_steps: 3
    exploration_fraction: 0.5
    exploration_final_eps: 0.05
  rainbow: {learning_rate: 0.001, v_min: -10.0, v_max: 110.0}
  policy_maml:                # policy_maml, norml, lirpg_meta: MAML-RL's fast lr and max KL; lr: the value head (baseline)
    {inner_learning_rate: 0.1, target_kl: 0.01, gae_lambda: 1.0, learning_rate: 0.001}
  pearl: {kl_weight: 0.1, context_size: 64}   # pearl: PEARL's KL weight (kl_lambda); transitions per context
  mql: {history_length: 32, meta_sample_size: 5000}   # mql: transitions of the recent history that give z; meta-training transitions kept for meta-testing
  test:                       # meta-testing: the same collection per gradient step for every method
    agent:                    # learning_rate, train_freq, gradient_steps, target_update_interval and
      learning_rate: 0.001    # exploration_fraction chosen by `sb3-metashape tune --scale small` (NO SHAPING on
      learning_starts: 200    # meta-training tasks, 10000 gradient steps): docs/results/tuning/cartpoles/TUNING.md
      train_freq: 4
      gradient_steps: 1
      batch_size: 64
      buffer_size: 50000
      target_update_interval: 1000
      exploration_fraction: 0.3   # of the run's env-step budget: the tuned schedule at a 10000-gradient-step horizon
      exploration_final_eps: 0.05
  stats: {bootstrap_reps: 2000}
  comparisons:                # the paper's pairwise claims beside P(OURS > method) (docs/experiments.md#comparisons)
    adaptation:               # Figure 4c: OURS' shaping at meta-test improves each context method
      - {name: ours_pearl_beats_pearl, better: ours_pearl, than: pearl, metric: auc}
      - {name: ours_mql_beats_mql, better: ours_mql, than: mql, metric: auc}

smoke:                        # the whole pipeline in a minute or two; numbers mean nothing
  distribution: {max_episode_steps: 100}
  split: {n_train: 6, n_test: 2}
  meta: {total_timesteps: 600, meta_batch_size: 3, steps_per_task: 20, gradient_steps: 2, batch_size: 16,
         buffer_size: 1000, target_update_interval: 200}
  test:
    agent: {learning_starts: 50, train_freq: 2, batch_size: 32, buffer_size: 2000, target_update_interval: 100}
    total_gradient_steps: 60
    eval_interval: 20
    n_eval_episodes: 1
  stats: {bootstrap_reps: 200}
  gates:                      # what must hold before this scale can rank methods (docs/experiments.md#gates)
    shaping:                  # the stock agent learns the raw task within the horizon: final return >= 80% of 100
      - {name: no_shaping_learns, method: no_shaping, metric: final_return, at_least: 80, share: 0.5}
    adaptation:               # no oracle here: plain Q-learning from OURS' theta learns within the horizon
      - {name: vanilla_maml_learns, method: vanilla_maml, metric: final_return, at_least: 80, share: 0.5}
  tune:                       # sb3-metashape tune (docs/tuning.md): 4 candidates x 2 tasks, seconds; numbers mean nothing
    grid:
      learning_rate: [0.001, 0.0005]
      train_freq+gradient_steps: [[2, 1], [1, 1]]
    seeds: [0, 1]
    tasks_per_seed: 1
    total_gradient_steps: 40
    eval_interval: 20
    methods:                  # sb3-metashape tune --method policy_maml: 2 candidates x 2 tasks
      policy_maml: {grid: {learning_rate: [0.1, 0.01]}}

small:                        # all methods, 5 seeds: ~30-40 min per case on 2 cores
  distribution: {max_episode_steps: 200}
  split: {n_train: 50, n_test: 3}   # 15 meta-test tasks in all: what fits every default method in ~45 min per case
  meta: {total_timesteps: 20000, steps_per_task: 100, gradient_steps: 25, batch_size: 32, buffer_size: 5000,
         target_update_interval: 1000}
  test:                       # the tuned NO SHAPING's median curve is 80% of the way at 3000 gradient steps and ~190
    total_gradient_steps: 5000  # from 4500 on (docs/results/tuning/cartpoles/TUNING.md)
    eval_interval: 250
    n_eval_episodes: 3
    agent: {exploration_fraction: 0.6}   # of this horizon's env steps: the tuned schedule (0.3 of 10000 steps' budget)
    method_agents:            # the SGD step size of the policy-gradient meta-test steps, chosen by `sb3-metashape
      policy_maml: {learning_rate: 0.01}    # tune --method <name> --scale small`:
      norml: {learning_rate: 0.00001}       # docs/results/tuning/cartpoles-<name>/TUNING.md (NORML: the grid's
                                            # smallest; below 1e-3 its ranking rises as the step shrinks)
  stats: {bootstrap_reps: 2000}
  gates:                      # what must hold before this scale can rank methods (docs/experiments.md#gates)
    shaping:                  # the stock agent learns the raw task within the horizon: final return >= 80% of 200
      - {name: no_shaping_learns, method: no_shaping, metric: final_return, at_least: 160, share: 0.5}
    adaptation:               # no oracle here: plain Q-learning from OURS' theta learns within the horizon
      - {name: vanilla_maml_learns, method: vanilla_maml, metric: final_return, at_least: 160, share: 0.5}
  tune:                       # sb3-metashape tune (docs/tuning.md): NO SHAPING on meta-training tasks only
    grid:                     # 2 x 2 x 2 x 2 = 16 candidates over test.agent; 96 jobs, ~40 min with --workers 2
      learning_rate: [0.00025, 0.001]
      target_update_interval: [250, 1000]
      train_freq+gradient_steps: [[4, 1], [1, 1]]   # env steps per gradient step: 4 or 1
      exploration_fraction: [0.1, 0.3]               # of each run's env-step budget (so: of the horizon)
    seeds: [0, 1, 2]
    tasks_per_seed: 2
    total_gradient_steps: 10000   # a probe (lr 1e-3, target every 500) reached 200 only after 7-9k gradient steps
    eval_interval: 500
    methods:                  # sb3-metashape tune --method <name> (docs/tuning.md): the step size of the
      policy_maml:            # policy-gradient meta-test steps (test.method_agents), on the sweep's horizon
        grid: {learning_rate: [0.1, 0.01, 0.003, 0.001, 0.0003, 0.0001]}
      norml:                  # below 0.0001 too: 0.0001, the smallest of the first grid, came first
        grid: {learning_rate: [0.1, 0.01, 0.003, 0.001, 0.0003, 0.0001, 0.00003, 0.00001]}

paper:                        # paper: 500 meta-train tasks, 200 meta-iterations of 10 tasks, 40 meta-test tasks
  distribution: {max_episode_steps: 200}   # v0's limit: at v1's 500 DQN falls (docs/results/cartpoles_episode_cap)
  split: {n_train: 500, n_test: 8}   # 8 meta-test tasks per seed (the paper: 40), what the sweeps afford here
  meta: {total_timesteps: 400000, steps_per_task: 200, gradient_steps: 50, batch_size: 32, buffer_size: 10000,
         target_update_interval: 2000}   # 400000 = 200 iterations x 10 tasks x 200 steps
  method_meta:                # each MAML method's own inner step size alpha (eq. 8; the paper gives none), chosen
    ours: {inner_learning_rate: 0.0003}   # by sb3-metashape tune --method <name> --case shaping --grid
    mddqn: {inner_learning_rate: 0.0001}  # meta.inner_learning_rate=0.01,0.001,0.0003,0.0001:
                                          # docs/results/paper/tuning/cartpoles-shaping-<name>-meta/TUNING.md
  test:
    total_gradient_steps: 10000
    eval_interval: 500
    n_eval_episodes: 10
    shaping_agents:           # each method's own settings of the shaping case, over test.agent, chosen by
                              # sb3-metashape tune --method <name> --case shaping --scale paper:
                              # docs/results/paper/tuning/cartpoles-shaping-<name>/TUNING.md
      no_shaping: {learning_rate: 0.001, target_update_interval: 1000, exploration_fraction: 0.3, n_steps: 1}
      ours: {learning_rate: 0.001, target_update_interval: 250, exploration_fraction: 0.3, n_steps: 3}
      naive_averaging: {learning_rate: 0.001, target_update_interval: 1000, exploration_fraction: 0.3, n_steps: 3}
      mddqn: {learning_rate: 0.001, target_update_interval: 1000, exploration_fraction: 0.3, n_steps: 3}
      rainbow_naive_averaging: {learning_rate: 0.00025, target_update_interval: 1000, exploration_fraction: 0.3,
                                n_steps: 1}
      lirpg_meta: {learning_rate: 0.00025, target_update_interval: 250, exploration_fraction: 0.3, n_steps: 3}
    method_agents:            # each method's own settings of the adaptation case, over test.agent, chosen by
                              # sb3-metashape tune --method <name> --case adaptation --scale paper:
                              # docs/results/paper/tuning/cartpoles-adaptation-<name>/TUNING.md
      vanilla_maml: {learning_rate: 0.00025, target_update_interval: 250, exploration_fraction: 0.1, n_steps: 1}
      ours: {learning_rate: 0.001, target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      naive_averaging: {learning_rate: 0.001, target_update_interval: 1000, exploration_fraction: 0.3, n_steps: 3}
      mddqn: {learning_rate: 0.00025, target_update_interval: 250, exploration_fraction: 0.3, n_steps: 3}
      rainbow_naive_averaging: {learning_rate: 0.001, target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      pearl: {learning_rate: 0.00025, target_update_interval: 250, exploration_fraction: 0.1, n_steps: 1}
      ours_pearl: {learning_rate: 0.001, target_update_interval: 250, exploration_fraction: 0.3, n_steps: 3}
      mql: {learning_rate: 0.00025, target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      ours_mql: {learning_rate: 0.001, target_update_interval: 1000, exploration_fraction: 0.3, n_steps: 3}
      policy_maml: {learning_rate: 0.001}   # the SGD step size of the policy-gradient meta-test steps
      norml: {learning_rate: 0.000001}      # the smallest of the grid: NORML's steps lower the return at each size
  stats: {bootstrap_reps: 10000}
  gates:                      # what must hold before this scale can rank methods (docs/experiments.md#gates)
    shaping:                  # the stock agent learns the raw task within the horizon: final return >= 80% of 200
      - {name: no_shaping_learns, method: no_shaping, metric: final_return, at_least: 160, share: 0.5}
    adaptation:               # no oracle here: plain Q-learning from OURS' theta learns within the horizon
      - {name: vanilla_maml_learns, method: vanilla_maml, metric: final_return, at_least: 160, share: 0.5}
  tune:                       # sb3-metashape tune --method <name> --case <case>: each method's own settings over
    grid:                     # test.agent, on 4 held-out tasks, the sweep's horizon (docs/tuning.md); 16 candidates
      learning_rate: [0.00025, 0.001]
      target_update_interval: [250, 1000]
      exploration_fraction: [0.1, 0.3]
      n_steps: [1, 3]
    methods:                  # the policy-gradient agents take a step size, not DQN's settings
      policy_maml: {grid: {learning_rate: [0.1, 0.01, 0.001, 0.0001]}}
      norml: {grid: {learning_rate: [0.001, 0.0001, 0.00001, 0.000001]}}   # 1e-6: 1e-5, the first grid's edge, came first
    seeds: [0, 1]
    tasks_per_seed: 2
