preset: mover_formation
seed: 5
device: cpu
iterations: 100000
checkpoint_interval: 0
keep_checkpoints: 3
output_dir: /tmp/exp/new_s5
advantage_norm: team_size
max_policy_lag: 0
num_actors: 2
torch_threads: 2
eval_episodes: 0
select_best_window: 20
envs:
  body: mover
  stage: stage1
  team_sizes:
  - 2
  - 3
  - 4
  - 5
  - 6
  tables:
  - square
  - rectangle
  - round
  envs_per_group: 8
  agents_per_group: 32
  team_size_share:
  - 2.0
  - 1.0
  - 1.0
  - 0.7
  - 0.5
  episode_length: 240
  reward_weights:
  - 0.2
  - 0.4
  - 0.2
  - 1.2
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  still_weight: 0.0
  stagger_episodes: true
  task_variant: teamhoi
  table_leg_friction: null
  table_mass_scale: 1.0
  eval_team_sizes:
  - 8
  spawn_radius:
  - 8.0
  - 8.0
ppo:
  horizon: 32
  gamma: 0.99
  gae_lambda: 0.95
  bootstrap_truncated: true
  clip: 0.2
  clip_final: null
  epochs: 4
  minibatch_size: 2048
  learning_rate: 0.0002
  learning_rate_schedule: linear
  learning_rate_final: 0.1
  log_std_final: null
  max_grad_norm: 1.0
  policy_average_decay: 0.95
  critic_coef: 2.0
  bounds_loss_coef: 10.0
  value_normalization: true
  obs_normalization: true
  task_reward_weight: 1.0
  style_reward_weight: 0.0
  spread_shaping: 0.0
  team_noise_correlation: 0.8
  team_noise_frame: table
  team_noise_team_sizes:
  - 2
amp:
  enabled: false
  far_motions: far_table_stage1.yaml
  near_motions: near_table_stage1.yaml
  hidden_sizes:
  - 1024
  - 512
  learning_rate: 2.0e-05
  loss_weight: 5.0
  gradient_penalty: 5.0
  logit_reg: 0.01
  weight_decay: 0.0001
  minibatch_size: 4096
  epochs: 6
  replay_size: 200000
  replay_keep_prob: 0.01
  demo_buffer_size: 200000
  demo_refresh: 512
  style_reward_scale: 2.0
network:
  architecture: teamhoi
  token_dim: 32
  tokenizer_hidden:
  - 64
  heads: 2
  ffn_dim: 64
  num_layers: 2
  head_hidden:
  - 128
  - 128
  log_std: -1.0
  teammate_padding: mask
  max_team_size: 8
  obs_norm_parts:
  - proprio
  - object
  - goal
  - teammates
  obs_norm_clip: 5.0
  mirror_symmetry: true
