# cartpoles.yaml with CartPole-v1's 500-step episodes in its paper block, a 20000-gradient-step horizon and a
# one-candidate grid: the small-tuned test.agent (docs/results/cartpoles_episode_cap/README.md)
defaults:
  distribution:
    pole_length_range:
    - 0.25
    - 5.0
  meta:
    learning_rate: 0.001
    inner_learning_rate: 0.01
    meta_batch_size: 10
    n_steps: 3
    exploration_fraction: 0.5
    exploration_final_eps: 0.05
  rainbow:
    learning_rate: 0.001
    v_min: -10.0
    v_max: 110.0
  policy_maml:
    inner_learning_rate: 0.1
    target_kl: 0.01
    gae_lambda: 1.0
    learning_rate: 0.001
  pearl:
    kl_weight: 0.1
    context_size: 64
  mql:
    history_length: 32
    meta_sample_size: 5000
  test:
    agent:
      learning_rate: 0.001
      learning_starts: 200
      train_freq: 4
      gradient_steps: 1
      batch_size: 64
      buffer_size: 50000
      target_update_interval: 1000
      exploration_fraction: 0.3
      exploration_final_eps: 0.05
  stats:
    bootstrap_reps: 2000
smoke:
  distribution:
    max_episode_steps: 100
  split:
    n_train: 6
    n_test: 2
  meta:
    total_timesteps: 600
    meta_batch_size: 3
    steps_per_task: 20
    gradient_steps: 2
    batch_size: 16
    buffer_size: 1000
    target_update_interval: 200
  test:
    agent:
      learning_starts: 50
      train_freq: 2
      batch_size: 32
      buffer_size: 2000
      target_update_interval: 100
    total_gradient_steps: 60
    eval_interval: 20
    n_eval_episodes: 1
  stats:
    bootstrap_reps: 200
  gates:
    shaping:
    - name: no_shaping_learns
      method: no_shaping
      metric: final_return
      at_least: 80
      share: 0.5
    adaptation:
    - name: vanilla_maml_learns
      method: vanilla_maml
      metric: final_return
      at_least: 80
      share: 0.5
  tune:
    grid:
      learning_rate:
      - 0.001
      - 0.0005
      train_freq+gradient_steps:
      - - 2
        - 1
      - - 1
        - 1
    seeds:
    - 0
    - 1
    tasks_per_seed: 1
    total_gradient_steps: 40
    eval_interval: 20
    methods:
      policy_maml:
        grid:
          learning_rate:
          - 0.1
          - 0.01
small:
  distribution:
    max_episode_steps: 200
  split:
    n_train: 50
    n_test: 3
  meta:
    total_timesteps: 20000
    steps_per_task: 100
    gradient_steps: 25
    batch_size: 32
    buffer_size: 5000
    target_update_interval: 1000
  test:
    total_gradient_steps: 5000
    eval_interval: 250
    n_eval_episodes: 3
    agent:
      exploration_fraction: 0.6
    method_agents:
      policy_maml:
        learning_rate: 0.01
      norml:
        learning_rate: 1.0e-05
  stats:
    bootstrap_reps: 2000
  gates:
    shaping:
    - name: no_shaping_learns
      method: no_shaping
      metric: final_return
      at_least: 160
      share: 0.5
    adaptation:
    - name: vanilla_maml_learns
      method: vanilla_maml
      metric: final_return
      at_least: 160
      share: 0.5
  tune:
    grid:
      learning_rate:
      - 0.00025
      - 0.001
      target_update_interval:
      - 250
      - 1000
      train_freq+gradient_steps:
      - - 4
        - 1
      - - 1
        - 1
      exploration_fraction:
      - 0.1
      - 0.3
    seeds:
    - 0
    - 1
    - 2
    tasks_per_seed: 2
    total_gradient_steps: 10000
    eval_interval: 500
    methods:
      policy_maml:
        grid:
          learning_rate:
          - 0.1
          - 0.01
          - 0.003
          - 0.001
          - 0.0003
          - 0.0001
      norml:
        grid:
          learning_rate:
          - 0.1
          - 0.01
          - 0.003
          - 0.001
          - 0.0003
          - 0.0001
          - 3.0e-05
          - 1.0e-05
paper:
  distribution:
    max_episode_steps: 500
  split:
    n_train: 500
    n_test: 8
  meta:
    total_timesteps: 400000
    steps_per_task: 200
    gradient_steps: 50
    batch_size: 32
    buffer_size: 10000
    target_update_interval: 2000
  test:
    total_gradient_steps: 20000
    eval_interval: 1000
    n_eval_episodes: 10
  stats:
    bootstrap_reps: 10000
  gates:
    shaping:
    - name: no_shaping_learns
      method: no_shaping
      metric: final_return
      at_least: 400
      share: 0.5
    adaptation:
    - name: vanilla_maml_learns
      method: vanilla_maml
      metric: final_return
      at_least: 160
      share: 0.5
  tune:
    grid:
      learning_rate:
      - 0.001
    seeds:
    - 0
    tasks_per_seed: 4
