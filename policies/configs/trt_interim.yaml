# The configuration of the shipped interim trt.onnx (policies/models/trt.md), kept as it was trained; the
# environment code has changed since (its randomisation is wider now), so it no longer reproduces that file.
# pi_trt: the trajectory tracker (paper, "Trajectory Tracking"; curriculum in "Simulation setup").
# `dualtrack train trt` reads this file; every key is a field of policies.training.td3.TD3Config (td3:) or
# policies.training.envs.EnvConfig (env:). Units: metres, seconds, m/s.
td3:
  seed: 1
  total_timesteps: 2000000
  gamma: 0.98
  batch_size: 256
  learning_starts: 5000
  updates_per_transition: 0.5    # one gradient step per 2 transitions: a single core is the budget
  exploration_noise: 0.1
  hidden_sizes: [128, 128]       # twice the updates/s of 256 x 256 (docs/BENCHMARKS.md, "Training throughput")
  torch_threads: 1
  checkpoint_every: 20000
  eval_every: 20000
  eval_episodes: 12
  stage_starts: [250000]         # stage 2 (random starts, join and follow) from 250k transitions
env:
  num_envs: 4
  stage: 1
  line_length_m: [4.0, 10.0]
  ref_speed_mps: [0.5, 1.2]
  stage2_box_m: [2.0, 2.0, 0.8]
  stage1_mix: 0.3
  extra_time_s: 3.0
  time_constant_s: [0.08, 0.6]    # holds the JSBSim vehicle's ~0.5 s lag (see EnvConfig)
  command_delay_steps: [0, 4]      # 0 to 0.16 s dead time; JSBSim's is about 0.14 s
  velocity_noise_mps: 0.02
  reward:
    following_eps_m2: 0.04
    error_clip_m: 3.0
    scale: 0.1
