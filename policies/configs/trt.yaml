# pi_trt: the trajectory tracker (paper, "Trajectory Tracking"; curriculum in "Simulation setup").
# `dualtrack train trt` reads this file; every key is a field of policies.training.td3.TD3Config (td3:) or
# policies.training.envs.EnvConfig (env:). Units: metres, seconds, m/s.
td3:
  seed: 1
  total_timesteps: 3100000       # about 10,000 episodes of about 309 steps (the paper's 10,000)
  gamma: 0.98
  batch_size: 256
  learning_starts: 10000
  updates_per_transition: 0.15   # the learner's core sets the pace: 0.15 fits 3.1M transitions in 60 min (docs/BENCHMARKS.md,
                                 # "The training loop"); 465k updates, 1.8x the interim tracker's 260k
  exploration_noise: 0.1
  hidden_sizes: [128, 128]
  torch_threads: 1
  collector: process             # the vehicles on the other core, in lockstep (policies/training/collect.py)
  round_steps: 50
  checkpoint_every: 50000
  eval_every: 100000
  eval_episodes: 24
  stage_starts: [600000]         # stage 2 (random starts, join and follow) from 600k transitions
env:
  num_envs: 4
  stage: 1
  line_length_m: [4.0, 10.0]
  ref_speed_mps: [0.5, 1.2]
  stage2_box_m: [2.0, 2.0, 0.8]
  stage1_mix: 0.3
  extra_time_s: 3.0
  # around both vehicles, wider than either (EnvConfig; docs/BENCHMARKS.md, "The JSBSim vehicle's velocity response")
  time_constant_s: [0.08, 0.7]
  command_delay_steps: [0, 6]
  accel_limit_mps2: [1.5, 3.0]
  wind_probability: 0.5
  wind_mps: [0.0, 5.0]
  turbulence_probability: 0.5
  velocity_noise_mps: 0.02
  reward:
    following_eps_m2: 0.04
    error_clip_m: 3.0
    scale: 0.1
