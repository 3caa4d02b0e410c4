# Paper scale: the real MoCapAct rollout datasets (small: 10+10, large: 100+100 rollouts per
# snippet). Point mocapact_dir at a directory holding `small/` and `large/` (each with the clip
# files, `dataset_metrics.npz` and `clip_splits/`), here or with `make data SCALE=paper MOCAPACT=DIR`.
scale: paper
data:
  mocapact_dir: null
