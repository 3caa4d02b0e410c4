# Smoke scale: seconds to minutes, for CI and tests. Same code path as the study.
scale: smoke
data:
  families: [stand, wave, squat]
  train_per_family: 1
  val_per_family: 1
  duration: [3.0, 4.0]
  small_rollouts: 1
  large_rollouts: 2
  quality_rollouts: 1
  seed: 0
  workers: 2
train:
  budget: 60              # the runs on Large; those on Small stop by patience or at small_data's cap
  common: {preset: nano, batch_size: 16, lr: 1.0e-3, schedule: constant, warmup: 10, val_interval: 10,
           patience: 2, snapshot_from: 10, val_windows: 256, checkpoint_interval: 30, log_interval: 10,
           obs_var_floor: 1.0e-4}
  pretrain: {data: large}
  finetune: {data: small, lr: 3.0e-4}
  scratch: {data: large}
  small_data: {steps: 80}
rollout: {max_steps: 80, batch_size: 4, workers: 2}
study: {seeds: [0, 1], pretrain_seeds: [0, 1], ablation_seeds: [0], jobs: 2, train_prompts: 1, val_prompts: 2,
        curve_prompts: 1, pushes: [10, 30], push_seconds: 0.6, long_seconds: 4.0, stress_prompts: 1,
        continuation_seconds: 0.6, scaling_rollouts: [0.5, 1, 2, 4], finetune_rollouts: [0.5, 1, 2],
        context_lengths: [1, 8, 32], context_cuts: [8], reduced_observations: no_activation, history_dropout: 0.5}
calibration:
  jobs: 2
  seeds: [100, 101]
  pretrain_seeds: [100]     # both fine-tuning seeds start from it
  prompts: 1
  watch: {patience: 2, patience_share: 1.0, steps: 40}
  pretrain_watch: {steps: 30}
  stopping: [{patience: 2}, {patience: 2, patience_share: 0.5}, {patience: 2, patience_progress: 0.05}, {patience: 2, patience_trend: 0.05}]
  points:
    - {regime: scratch, data: small, lr: 1.0e-3, seeds: [100]}  # a point's own seeds
    - {regime: scratch, data: small, lr: 3.0e-3, seeds: [100]}  # a second rate for it
    - {regime: scratch, data: small, lr: 1.0e-3, steps: 60, seeds: [101]}  # a longer watch: not a rate
    - {regime: finetune, data: small, lr: 3.0e-4}
    - {regime: finetune, data: small, head_first: 10}
