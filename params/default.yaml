# Default scale: the embedded study on a laptop CPU, with a dataset the project simulates itself.
scale: default
data:
  families: [stand, wave, arm_swing, arms_raise, reach, head, twist, side_bend, fwd_bend, squat,
             weight_shift, sway, combo]
  train_per_family: 4     # 52 training behaviours
  val_per_family: 1       # 13 held-out validation behaviours
  duration: [6.0, 10.0]
  small_rollouts: 2       # Small: S = R = 2 per snippet
  large_rollouts: 20      # Large: S = R = 20 (10 x Small, as MoCapAct's 10/10 vs 100/100)
  noise: 0.1
  quality_rollouts: 3
  seed: 0
  workers: 2
# Training: MoCapAct's GPT at laptop size (micro: 4 layers, 4 heads, width 128, 0.83 M parameters).
# MoCapAct's own recipe (dropout 0.1, lr 3e-6, no schedule, millions of steps) is meant for 57 M
# parameters on GPUs; at this size a GPT needs no dropout and lr 1e-3 with warm-up and cosine decay
# (reference/study-calibration.md). Fine-tuning uses a lower learning rate than pretraining, as the paper.
train:
  common: {preset: micro, dropout: 0.0, steps: 2000, batch_size: 64, lr: 1.0e-3, schedule: cosine,
           warmup: 100, min_lr_ratio: 0.1, weight_decay: 0.1, val_interval: 200, val_windows: 2048,
           checkpoint_interval: 250, obs_var_floor: 1.0e-4, threads: 2}
  pretrain: {data: large}
  finetune: {data: small, lr: 3.0e-4, freeze: none}
  scratch: {data: large}
# Motion completion (MoCapAct's protocol): random start frame, 32 expert prompt steps, then the policy
# until it falls or 500 steps (15 s, prompt included).
rollout: {episodes_per_clip: 2, max_steps: 500, batch_size: 16, workers: 2, seed: 0}
