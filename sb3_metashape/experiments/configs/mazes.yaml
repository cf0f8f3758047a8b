# Grid mazes (paper section 5.1): all 8x8 maps (walls, start, goal), +1 at the goal, gamma 0.99; mD3QN = MazeCNN.
# Each scale's block is merged into `defaults`; values the paper's main text does not give are our choices.
defaults:
  distribution: {size: 8, wall_prob: 0.3, max_episode_steps: 100, random_start: true}  # random starts: every part of a map is seen
  meta:
    learning_rate: 0.001      # the outer step size beta: 1e-3 ranks V* sooner than 5e-4 (docs/results/prior_budget/)
    inner_learning_rate: 0.01
    meta_batch_size: 10       # paper: 10 tasks per meta-iteration
    n_steps: 3
    exploration_fraction: 0.5
    exploration_final_eps: 0.1
  rainbow: {learning_rate: 0.001, v_min: -1.0, v_max: 2.0}   # the meta step size
  policy_maml:                # policy_maml, norml, lirpg_meta: MAML-RL's fast lr and max KL; lr: the value head (baseline)
    {inner_learning_rate: 0.1, target_kl: 0.01, gae_lambda: 1.0, learning_rate: 0.001}
  pearl: {kl_weight: 0.1, context_size: 64}   # pearl: PEARL's KL weight (kl_lambda); transitions per context
  mql: {history_length: 32, meta_sample_size: 5000}   # mql: transitions of the recent history that give z; meta-training transitions kept for meta-testing
  test:
    agent:                    # learning_rate, target_update_interval and exploration_fraction chosen by
      learning_rate: 0.0005   # `sb3-metashape tune --domain mazes --scale small` (NO SHAPING, stock DQN with an MLP,
      learning_starts: 200    # on meta-training maps, 5000 gradient steps): docs/results/tuning/mazes/TUNING.md;
      train_freq: 4           # no candidate solves the maps without shaping at that horizon (mean AUC <= 0.14)
      gradient_steps: 1
      batch_size: 32
      buffer_size: 50000
      target_update_interval: 1000
      exploration_fraction: 0.1   # of the run's env-step budget
      exploration_final_eps: 0.05
  random_noise_scale: 1.0
  stats: {bootstrap_reps: 2000}
  gates:                      # what must hold before a scale can rank methods (docs/experiments.md#gates)
    shaping:                  # Phi = V* must help, and must solve most maps within the horizon (return 1 = solved)
      - {name: oracle_beats_no_shaping, better: oracle, than: no_shaping, metric: auc}
      - {name: oracle_solves, method: oracle, metric: final_return, at_least: 1.0, share: 0.8}
    adaptation:               # no oracle here: plain Q-learning from OURS' theta solves most maps within the horizon
      - {name: vanilla_maml_solves, method: vanilla_maml, metric: final_return, at_least: 1.0, share: 0.5}
  comparisons:                # the paper's pairwise claims beside P(OURS > method) (docs/experiments.md#comparisons)
    adaptation:               # Figure 4c: OURS' shaping at meta-test improves each context method
      - {name: ours_pearl_beats_pearl, better: ours_pearl, than: pearl, metric: auc}
      - {name: ours_mql_beats_mql, better: ours_mql, than: mql, metric: auc}
    shaping:                  # C5 (Figure 4a): the hand-designed potentials beat no shaping
      - {name: manhattan_beats_no_shaping, better: manhattan, than: no_shaping, metric: auc}
      - {name: euclidean_beats_no_shaping, better: euclidean, than: no_shaping, metric: auc}

smoke:                        # 5x5 mazes: the whole pipeline in a minute or two; numbers mean nothing
  distribution: {size: 5, max_episode_steps: 25}
  split: {n_train: 6, n_test: 2}
  meta: {total_timesteps: 300, meta_batch_size: 3, steps_per_task: 20, gradient_steps: 2, batch_size: 16,
         buffer_size: 500, target_update_interval: 100}
  test:
    agent: {learning_starts: 25, train_freq: 2, batch_size: 16, buffer_size: 1000, target_update_interval: 50}
    total_gradient_steps: 20
    eval_interval: 10
    n_eval_episodes: 1
  stats: {bootstrap_reps: 200}
  tune:                       # sb3-metashape tune (docs/tuning.md): 4 candidates x 2 tasks, seconds; numbers mean nothing
    grid:
      learning_rate: [0.0005, 0.001]
      target_update_interval: [50, 100]
    seeds: [0, 1]
    tasks_per_seed: 1
    total_gradient_steps: 20
    eval_interval: 10

small:                        # all methods, seeds 0-4, 2 unseen maps per seed (docs/results/small/mazes-*)
  split: {n_train: 1000, n_test: 2}   # 10 maps in all: what fits every default method in ~2 h per case
  meta: {total_timesteps: 200000, steps_per_task: 50, gradient_steps: 10, batch_size: 32, buffer_size: 5000,
         target_update_interval: 2000}   # the paper's meta block for 400 of its 1000 iterations (4000 meta-updates):
                                         # OURS' V_theta reaches a median Spearman of 0.84 with V* (docs/results/prior_budget/)
  test:
    total_gradient_steps: 5000  # 20k env steps per map: ORACLE solves the maps (gate below)
    eval_interval: 500
    n_eval_episodes: 3        # random starts: average a few episodes
    shaping_network: {policy: MlpPolicy}   # shaping only: stock DQN with SB3's MLP on the flattened frame; V_theta stays the CNN
    method_agents:            # the SGD step size of the policy-gradient meta-test steps, chosen by `sb3-metashape
      policy_maml: {learning_rate: 0.01}    # tune --method <name> --scale small --seeds 0` (seed 0 only: its
      norml: {learning_rate: 0.00001}       # meta-training takes ~2 h): docs/results/tuning/mazes-<name>/TUNING.md
  tune:                       # sb3-metashape tune (docs/tuning.md): NO SHAPING (stock DQN, MLP) on meta-training mazes only
    grid:                     # 2 x 2 x 2 = 8 candidates over test.agent
      learning_rate: [0.0005, 0.001]
      target_update_interval: [250, 1000]
      exploration_fraction: [0.1, 0.3]               # of each run's env-step budget (so: of the horizon)
    seeds: [0, 1, 2]
    tasks_per_seed: 2
    total_gradient_steps: 5000  # the small horizon
    eval_interval: 500
    methods:                  # sb3-metashape tune --method <name> (docs/tuning.md): the step size of the
      policy_maml:            # policy-gradient meta-test steps (test.method_agents), on the sweep's horizon;
        grid: {learning_rate: [0.1, 0.01, 0.001, 0.0001, 0.00001]}   # decades over CartPoles' two choices
      norml:
        grid: {learning_rate: [0.1, 0.01, 0.001, 0.0001, 0.00001]}

paper:                        # paper: 1000 maps, 1000 meta-iterations of 10 tasks, 40 test maps
  split: {n_train: 1000, n_test: 4}   # 4 unseen maps per seed (the paper: 40), 20 in all: what the sweeps afford here
  meta: {total_timesteps: 500000, steps_per_task: 50, gradient_steps: 10, batch_size: 32, buffer_size: 5000,
         target_update_interval: 2000}   # 500000 = 1000 iterations x 10 tasks x 50 steps
  method_meta:                # each MAML method's own inner step size alpha (eq. 8), chosen by sb3-metashape tune
    ours: {inner_learning_rate: 0.0001}   # --method <name> --case shaping --grid meta.inner_learning_rate=0.01,0.001,0.0001:
                                          # docs/results/paper/tuning/mazes-shaping-<name>-meta/TUNING.md (a near tie);
                                          # mddqn: meta.inner_learning_rate's 0.01 (a near tie too)
  test:
    total_gradient_steps: 5000  # 20k env steps per map, as at small: ORACLE solves the maps (gate oracle_solves)
    eval_interval: 500
    n_eval_episodes: 3        # random starts: average a few episodes
    shaping_network: {policy: MlpPolicy}   # shaping only: stock DQN with SB3's MLP on the flattened frame
    shaping_agents:           # each method's own settings of the shaping case, over test.agent, chosen by
                              # sb3-metashape tune --method <name> --case shaping --scale paper:
                              # docs/results/paper/tuning/mazes-shaping-<name>/TUNING.md
      no_shaping: {target_update_interval: 250, exploration_fraction: 0.3, n_steps: 3}
      ours: {target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      manhattan: {target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      euclidean: {target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      oracle: {target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      random_noise: {target_update_interval: 1000, exploration_fraction: 0.1, n_steps: 1}
      random_network: {target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      oracle_x0.25: {target_update_interval: 250, exploration_fraction: 0.3, n_steps: 3}
      oracle_x0.5: {target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      oracle_x2: {target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      naive_averaging: {target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      rainbow_naive_averaging: {target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      mddqn: {target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
    method_agents:            # each method's own settings of the adaptation case, over test.agent, chosen by
                              # sb3-metashape tune --method <name> --case adaptation --scale paper:
                              # docs/results/paper/tuning/mazes-adaptation-<name>/TUNING.md
      ours: {target_update_interval: 1000, exploration_fraction: 0.1, n_steps: 3}
      vanilla_maml: {target_update_interval: 250, exploration_fraction: 0.3, n_steps: 3}
      naive_averaging: {target_update_interval: 1000, exploration_fraction: 0.1, n_steps: 3}
      rainbow_naive_averaging: {target_update_interval: 250, n_steps: 3}   # noisy nets: no epsilon to tune
      mddqn: {target_update_interval: 1000, exploration_fraction: 0.3, n_steps: 3}
      random_network: {target_update_interval: 1000, exploration_fraction: 0.3, n_steps: 3}
      random_noise: {target_update_interval: 1000, exploration_fraction: 0.3, n_steps: 1}   # learns no map: the ranking is noise
      pearl: {target_update_interval: 250, exploration_fraction: 0.1, n_steps: 3}
      ours_pearl: {target_update_interval: 1000, exploration_fraction: 0.3, n_steps: 3}
      mql: {target_update_interval: 1000, exploration_fraction: 0.1, n_steps: 1}
      ours_mql: {target_update_interval: 250, exploration_fraction: 0.3, n_steps: 3}
  stats: {bootstrap_reps: 10000}
  tune:                       # sb3-metashape tune --method <name> --case <case>: each method's own settings over
    grid:                     # test.agent, on 4 validation maps, the sweep's horizon (docs/tuning.md); 8 candidates,
      target_update_interval: [250, 1000]   # test.agent's learning rate kept: ~20 method-cases to tune
      exploration_fraction: [0.1, 0.3]
      n_steps: [1, 3]
    seeds: [0, 1]
    tasks_per_seed: 2
