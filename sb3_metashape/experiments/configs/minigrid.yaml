# MiniGrid layouts (not in the paper): task k is the layout of MiniGrid-SimpleCrossingS9N2-v0 for reset seed k (a 9x9
# room, two walls with one gap each between the start at the top left and the goal at the bottom right; a few hundred
# distinct layouts), the whole grid's cell encoding as observation, absolute moves, reward 1 at the goal and 100 steps
# per episode (sb3_metashape.tasks.minigrid); mD3QN = MazeCNN. A third-party family through the paper's pipeline:
# every value is our choice, taken from the mazes' file where nothing says otherwise.
defaults:
  distribution: {env_id: MiniGrid-SimpleCrossingS9N2-v0, max_steps: 100}   # the mazes' reward and episode length
  meta:
    learning_rate: 0.001      # the outer step size beta (mazes' value)
    inner_learning_rate: 0.01
    meta_batch_size: 10
    n_steps: 3
    exploration_fraction: 0.5
    exploration_final_eps: 0.1
  rainbow: {learning_rate: 0.001, v_min: -1.0, v_max: 2.0}   # returns lie in [0, 1]
  policy_maml:
    {inner_learning_rate: 0.1, target_kl: 0.01, gae_lambda: 1.0, learning_rate: 0.001}
  pearl: {kl_weight: 0.1, context_size: 64}
  mql: {history_length: 32, meta_sample_size: 5000}
  test:
    agent:                    # the mazes' tuned stock DQN; each method's own settings come from tune (below)
      learning_rate: 0.0005
      learning_starts: 200
      train_freq: 4
      gradient_steps: 1
      batch_size: 32
      buffer_size: 50000
      target_update_interval: 1000
      exploration_fraction: 0.1   # of the run's env-step budget
      exploration_final_eps: 0.05
  random_noise_scale: 1.0
  stats: {bootstrap_reps: 2000, solved_return: 1.0}   # the return of a layout solved (the figure: its solve ratio)
  gates:                      # what must hold before a scale can rank methods (docs/experiments.md#gates)
    shaping:                  # the oracle potential must help, and must solve most layouts within the horizon
      - {name: oracle_beats_no_shaping, better: oracle, than: no_shaping, metric: auc}
      - {name: oracle_solves, method: oracle, metric: final_return, at_least: 1.0, share: 0.8}   # return 1 = solved
  comparisons:                # the paper's pairwise claims beside P(OURS > method) (docs/experiments.md#comparisons)
    adaptation:               # Figure 4c: OURS' shaping at meta-test improves each context method
      - {name: ours_pearl_beats_pearl, better: ours_pearl, than: pearl, metric: auc}
      - {name: ours_mql_beats_mql, better: ours_mql, than: mql, metric: auc}
    shaping:                  # not a claim of the paper: whether a prior meta-trained without MAML's inner step helps
      - {name: naive_averaging_beats_no_shaping, better: naive_averaging, than: no_shaping, metric: auc}

smoke:                        # the whole pipeline in a minute or two; numbers mean nothing
  split: {n_train: 6, n_test: 2}
  meta: {total_timesteps: 300, meta_batch_size: 3, steps_per_task: 20, gradient_steps: 2, batch_size: 16,
         buffer_size: 500, target_update_interval: 100}
  test:
    agent: {learning_starts: 25, train_freq: 2, batch_size: 16, buffer_size: 1000, target_update_interval: 50}
    total_gradient_steps: 20
    eval_interval: 10
    n_eval_episodes: 1
  stats: {bootstrap_reps: 200}
  tune:                       # sb3-metashape tune (docs/tuning.md): 2 candidates x 2 tasks, seconds; numbers mean nothing
    grid:
      n_steps: [1, 3]
    seeds: [0, 1]
    tasks_per_seed: 1
    total_gradient_steps: 20
    eval_interval: 10

small:                        # OURS against NO SHAPING and ORACLE on held-out layouts, seeds 0-4
  split: {n_train: 100, n_test: 4}
  meta: {total_timesteps: 100000, steps_per_task: 50, gradient_steps: 10, batch_size: 32, buffer_size: 5000,
         target_update_interval: 2000}   # 200 meta-iterations of 10 layouts
  method_meta:                # OURS' inner step size alpha (eq. 8), chosen by sb3-metashape tune --method ours --case
    ours: {inner_learning_rate: 0.01}   # shaping --grid meta.inner_learning_rate=0.01,0.001,0.0003:
                                        # docs/results/tuning/minigrid-ours-meta/TUNING.md
  test:
    total_gradient_steps: 5000  # 20k env steps per layout
    eval_interval: 500
    n_eval_episodes: 1        # a fixed start and deterministic moves: one greedy episode is the policy's return
    shaping_agents:           # each method's own settings, over test.agent, chosen by sb3-metashape tune --method
                              # <name> --case shaping: docs/results/tuning/minigrid-<name>/TUNING.md
      oracle: {target_update_interval: 500, exploration_fraction: 0.1, n_steps: 3}
      no_shaping: {target_update_interval: 500, exploration_fraction: 0.3, n_steps: 3}
      ours: {target_update_interval: 500, exploration_fraction: 0.1, n_steps: 3}
      naive_averaging: {target_update_interval: 500, exploration_fraction: 0.1, n_steps: 3}
  stats: {bootstrap_reps: 2000}
  tune:                       # sb3-metashape tune --method <name> --case shaping: each method's own settings over
    grid:                     # test.agent (test.shaping_agents) on 4 held-out layouts, 8 candidates
      target_update_interval: [500, 1000]
      exploration_fraction: [0.1, 0.3]
      n_steps: [1, 3]
    seeds: [0, 1]
    tasks_per_seed: 2

paper:                        # no paper setting: the mazes' paper budget (1000 meta-iterations of 10 tasks)
  split: {n_train: 100, n_test: 4}
  meta: {total_timesteps: 500000, steps_per_task: 50, gradient_steps: 10, batch_size: 32, buffer_size: 5000,
         target_update_interval: 2000}
  test:
    total_gradient_steps: 10000
    eval_interval: 500
    n_eval_episodes: 1
  stats: {bootstrap_reps: 10000}
