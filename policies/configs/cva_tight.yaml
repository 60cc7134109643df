# pi_cva fine-tuned for tighter detours: run C's networks (runs/train/cva_demo/checkpoint.pt, 350k
# transitions) under r_2 with l_m penalising only below 0.40 m of clearance (run C: 1.0 m), with a
# fresh replay buffer (no transition scored under run C's reward) and no demonstrations.
td3:
  seed: 5
  total_timesteps: 160000
  gamma: 0.99
  learning_starts: 5000            # the first update waits for 5,000 transitions of the loaded actor
  updates_per_transition: 1.0
  hidden_sizes: [128, 128]
  exploration_noise: 0.2
  torch_threads: 1
  checkpoint_every: 10000
  eval_every: 20000
  eval_episodes: 24
  stage_starts: [0, 20000]         # 0.25 m cylinders for 20k transitions, then cuboids
  init_from: runs/train/cva_demo/checkpoint.pt
env:
  num_envs: 4
  stage: 2
  cva_max_steps: 250
  goal_radius_m: 0.2
  collision_m: 0.35
  time_constant_s: [0.08, 0.6]
  command_delay_steps: [0, 4]
  range_noise_m: [0.0, 0.02]
  dropout: [0.0, 0.1]
  reward:
    error_clip_m: 3.0
    scale: 0.1
    beyond_goal_m: 0.5
    step_penalty: 1.0
    alpha_7: 0.3
    lm_safe_m: 0.40
