# pi_cva candidate (issue 20): cva.yaml with a collision that costs more than any way on (alpha_9 1000)
# and a stronger clearance term (alpha_6 4). Chosen on the validation sets against cva.yaml, or dropped.
# `dualtrack train cva` reads this file; keys are fields of policies.training.td3.TD3Config (td3:) and
# policies.training.envs.EnvConfig (env:). Units: metres, seconds, m/s.
td3:
  seed: 1
  total_timesteps: 1000000         # the paper's 50,000 episodes of 20 steps
  gamma: 0.99                      # a 4 s horizon: going round a cuboid takes 3-4 s
  learning_starts: 5000
  updates_per_transition: 0.5
  hidden_sizes: [128, 128]
  exploration_noise: 0.3           # the action is a change of the command: 0.1 explores too little velocity
  torch_threads: 1
  collector: process               # the vehicles on the other core, in lockstep (policies/training/collect.py)
  round_steps: 50
  checkpoint_every: 25000
  eval_every: 50000
  eval_episodes: 48
  demo_transitions: 60000          # apf demonstrations of the planar stages prefill the replay buffer
  stage_starts: [60000, 150000, 350000]  # 0.25 m cylinders, cuboids, then 3D structures mixed with cuboids
env:
  num_envs: 4
  stage: 1
  cva_max_steps: 250               # 10 s (the paper's 20 steps = 0.8 s cannot reach a goal 4 m away)
  goal_radius_m: 0.2
  collision_m: 0.35
  # around both vehicles, wider than either (EnvConfig; docs/BENCHMARKS.md, "The JSBSim vehicle's velocity response")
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
    beyond_goal_m: 0.5              # c(t) ignores obstacles beyond the goal (see RewardConfig)
    step_penalty: 1.0               # arrive soon (see RewardConfig)
    alpha_6: 4.0                    # clearance under lm_safe_m (1 m) costs 4 a metre per step (cva.yaml: 2)
    alpha_9: 1000.0                 # a collision costs more than any discounted run of step costs (<= ~9 x 100)
    alpha_7: 0.3                    # c(t)'s weight (paper 3): at 3, -27 |v| heading into a region outweighed the progress
    alpha_dev: 2.0                  # the deviation from the line costs (see RewardConfig)
    deviation_free_m: 0.3
