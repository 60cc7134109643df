# The configuration of the shipped interim cva.onnx (policies/models/cva.md), kept as it was trained; the
# environment code has changed since (its randomisation is wider now), so it no longer reproduces that file.
# pi_cva (the shipped one, run C): TD3 from 60k transitions of apf demonstrations; see policies/models/cva.md.
td3:
  seed: 4
  total_timesteps: 500000
  gamma: 0.99                      # a 4 s horizon: going round a cuboid takes 3-4 s
  learning_starts: 5000
  updates_per_transition: 1.0
  hidden_sizes: [128, 128]
  exploration_noise: 0.3           # the action is a change of the command: 0.1 explores too little velocity
  torch_threads: 1
  checkpoint_every: 10000
  eval_every: 20000
  eval_episodes: 24
  demo_transitions: 60000          # apf demonstrations prefill the replay buffer (policies/training/td3.py)
  stage_starts: [60000, 140000]    # 0.25 m cylinders from 60k, cuboids from 140k transitions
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
    beyond_goal_m: 0.5              # c(t) ignores obstacles beyond the goal (see RewardConfig)
    step_penalty: 1.0               # arrive soon (see RewardConfig)
    alpha_7: 0.3                    # c(t)'s weight (paper 3): at 3, -27 |v| heading into a region outweighed the progress
