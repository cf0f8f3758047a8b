# CoinRun (paper section 5.1): Procgen CoinRun levels (task k = level k), pixel input, mD3QN = CNN (NatureCNN).
# Aggregated as the paper does: mean and std over runs of the solve ratio (a level counts as solved at return 10).
# Each scale's block is merged into `defaults`; values the paper's main text does not give are our choices.
defaults:
  distribution: {distribution_mode: easy, max_episode_steps: 1000}
  meta:
    learning_rate: 0.0005
    inner_learning_rate: 0.01
    meta_batch_size: 10
    n_steps: 3
    exploration_fraction: 0.5
    exploration_final_eps: 0.05
  rainbow: {learning_rate: 0.0005, v_min: -1.0, v_max: 12.0}
  policy_maml:                # policy_maml, norml, lirpg_meta: MAML-RL's fast lr and max KL; lr: the value head (baseline)
    {inner_learning_rate: 0.1, target_kl: 0.01, gae_lambda: 1.0, learning_rate: 0.001}
  pearl: {kl_weight: 0.1, context_size: 64}   # pearl: PEARL's KL weight (kl_lambda); transitions per context
  mql: {history_length: 32, meta_sample_size: 5000}   # mql: transitions of the recent history that give z; meta-training transitions kept for meta-testing
  test:
    agent:
      learning_rate: 0.0005
      learning_starts: 500
      train_freq: 4
      gradient_steps: 1
      batch_size: 32
      buffer_size: 50000
      target_update_interval: 1000
      exploration_fraction: 0.3
      exploration_final_eps: 0.05
  stats: {bootstrap_reps: 2000, solved_return: 10.0}
  comparisons:                # the paper's pairwise claims beside P(OURS > method) (docs/experiments.md#comparisons)
    adaptation:               # Figure 4c: OURS' shaping at meta-test improves each context method
      - {name: ours_pearl_beats_pearl, better: ours_pearl, than: pearl, metric: auc}
      - {name: ours_mql_beats_mql, better: ours_mql, than: mql, metric: auc}

smoke:
  distribution: {max_episode_steps: 50}
  split: {n_train: 6, n_test: 2}
  meta: {total_timesteps: 300, meta_batch_size: 3, steps_per_task: 20, gradient_steps: 2, batch_size: 16,
         buffer_size: 500, target_update_interval: 100}
  test:
    agent: {learning_starts: 25, train_freq: 2, batch_size: 16, buffer_size: 1000, target_update_interval: 50}
    total_gradient_steps: 20
    eval_interval: 10
    n_eval_episodes: 1
  stats: {bootstrap_reps: 200}

small:                        # under 3 hours per case on 2 cores (adaptation ~2 h, shaping ~1.5 h)
  distribution: {max_episode_steps: 300}
  split: {n_train: 100, n_test: 8}
  meta: {total_timesteps: 30000, steps_per_task: 100, gradient_steps: 10, batch_size: 32, buffer_size: 3000,
         target_update_interval: 1000}
  test:
    total_gradient_steps: 1000
    eval_interval: 250
    n_eval_episodes: 2
  tune:                       # sb3-metashape tune (docs/tuning.md): does stock DQN learn a level at 5x the small horizon?
    grid:                     # (docs/results/tuning/coinrun/TUNING.md: no candidate does; the small block is unchanged)
      learning_rate: [0.0005, 0.001]
      target_update_interval: [250, 1000]
    seeds: [0]
    tasks_per_seed: 2
    total_gradient_steps: 5000
    eval_interval: 500

paper:                        # paper: 2000 levels, 1500 meta-iterations, 1000 held-out levels
  split: {n_train: 2000, n_test: 1000}
  meta: {total_timesteps: 1500000, steps_per_task: 100, gradient_steps: 20, batch_size: 32, buffer_size: 10000,
         target_update_interval: 5000}   # 1500000 = 1500 iterations x 10 levels x 100 steps
  test:
    total_gradient_steps: 25000
    eval_interval: 2500
    n_eval_episodes: 5
  stats: {bootstrap_reps: 10000}
