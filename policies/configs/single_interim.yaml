# The configuration of the shipped interim single.onnx (policies/models/single.md), kept as it was trained; the
# environment code has changed since (its randomisation is wider now), so it no longer reproduces that file.
# The single agent of the paper's appendix: tracking and avoidance in one policy.
td3:
  seed: 3
  total_timesteps: 400000
  gamma: 0.98
  learning_starts: 5000
  updates_per_transition: 0.5
  hidden_sizes: [256, 256]
  torch_threads: 1
  checkpoint_every: 10000
  eval_every: 20000
  eval_episodes: 24
  stage_starts: [150000]           # cuboids from 150k transitions
env:
  num_envs: 4
  stage: 1
  cva_max_steps: 250
  goal_radius_m: 0.2
  collision_m: 0.35
  reward:
    error_clip_m: 3.0
    scale: 0.1
