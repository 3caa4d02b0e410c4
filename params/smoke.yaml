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
