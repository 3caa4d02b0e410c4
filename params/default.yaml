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
