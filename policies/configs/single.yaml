# The single agent of the paper's appendix (tracking and avoidance in one policy), as the fair baseline of
# issue 20: the dual agent's budget (the wall time of pi_trt's and pi_cva's runs together), demonstrations,
# reward machinery (RewardConfig.single_form: dual) and randomisation, the cva curriculum's worlds.
# Keys are fields of policies.training.td3.TD3Config (td3:) and policies.training.envs.EnvConfig (env:).
td3:
  seed: 1
  total_timesteps: 2000000         # about the dual agent's 150 min at the single agent's rate (docs/BENCHMARKS.md)
  gamma: 0.99
  learning_starts: 5000
  updates_per_transition: 0.5
  hidden_sizes: [256, 256]         # one network for both jobs: the two dual networks' parameters together
  exploration_noise: 0.3           # pi_cva's
  torch_threads: 1
  collector: process
  round_steps: 50
  checkpoint_every: 25000
  eval_every: 50000
  eval_episodes: 48
  demo_transitions: 60000          # apf demonstrations of the planar stages, as pi_cva's
  stage_starts: [300000, 900000]   # cuboids, then the 3D worlds mixed with cuboids
env:
  num_envs: 4
  stage: 1
  cva_max_steps: 250
  goal_radius_m: 0.2
  collision_m: 0.35
  time_constant_s: [0.08, 0.7]
  command_delay_steps: [0, 6]
  accel_limit_mps2: [1.5, 3.0]
  wind_probability: 0.5
  wind_mps: [0.0, 5.0]
  turbulence_probability: 0.5
  range_noise_m: [0.0, 0.03]
  dropout: [0.0, 0.15]
  sector_loss_probability: 0.3
  sector_loss: [0.0, 0.3]
  moving_probability: 0.3
  moving_speed_mps: [0.1, 0.5]
  structure_share: 0.5
  heuristic_form: 3d
  reward:
    error_clip_m: 3.0
    scale: 0.1
    single_form: dual               # pi_trt's terms and pi_cva's penalties (see RewardConfig)
    alpha_7: 0.3                    # pi_cva's weight of c(t)
