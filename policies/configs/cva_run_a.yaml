# pi_cva run A (not shipped): the progress-form reward with the paper's weights, no demonstrations.
td3:
  seed: 2
  total_timesteps: 640000
  gamma: 0.98
  learning_starts: 5000
  updates_per_transition: 0.5
  hidden_sizes: [256, 256]
  torch_threads: 1
  checkpoint_every: 10000
  eval_every: 20000
  eval_episodes: 24
  stage_starts: [100000, 220000]   # 0.25 m cylinders from 100k, cuboids from 220k transitions
env:
  num_envs: 4
  stage: 1
  cva_max_steps: 250               # 10 s (the paper's 20 steps = 0.8 s cannot reach a goal 4 m away)
  goal_radius_m: 0.2
  collision_m: 0.35
  time_constant_s: [0.08, 0.6]
  command_delay_steps: [0, 4]
  range_noise_m: [0.0, 0.02]
  dropout: [0.0, 0.1]
  reward:
    error_clip_m: 3.0
    scale: 0.1
