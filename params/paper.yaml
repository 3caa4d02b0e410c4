# Paper scale: the real MoCapAct rollout datasets (small: 10+10, large: 100+100 rollouts per
# snippet). Point mocapact_dir at a directory holding `small/` and `large/` (each with the clip
# files and `dataset_metrics.npz`; without `clip_splits/`, the release's lists that ship in
# hmg/mocapact/splits/ are used), here or with `make data SCALE=paper MOCAPACT=DIR`.
# `make figures SCALE=rehearsal` runs this path, with these settings, on a stand-in (params/rehearsal.yaml).
scale: paper
data:
  mocapact_dir: null
  mocap_file: null       # dm_control's CMU 2020 mocap file (cmu_2020_dfe3e9e0.h5): termination's reference
  experts_dir: null      # MoCapAct's clip experts (<snippet>/eval_rsi/model/): they drive the prompt
# MoCapAct's GPT and recipe (docs/protocols.md): 8 layers, 8 heads, width 768, context 32,
# dropout 0.1, batch 256, AdamW (0.9, 0.95), weight decay 0.1, clip 1.0, no schedule, validation every
# 50 k steps. The paper pretrains for 2 M steps at lr 3e-6 and fine-tunes for 400 k steps at 3e-7.
train:
  budget: 2000000      # pretraining and both baselines 2 M steps, fine-tuning 400 K (the paper's Table 1)
  common: {preset: paper, batch_size: 256, lr: 3.0e-6, schedule: constant, warmup: 0,
           weight_decay: 0.1, grad_clip: 1.0, loss: gaussian_nll, upsample: true, val_interval: 50000,
           val_windows: 65536, checkpoint_interval: 20000, log_interval: 100, threads: 8}
  pretrain: {data: large, loss: mse}
  finetune: {data: small, lr: 3.0e-7}
  scratch: {data: large}
# Does the history help? The context-length curve, the ablation without actuator_activation, history dropout.
study: {context_lengths: [1, 4, 16, 32], context_cuts: [1, 4, 16], reduced_observations: no_activation,
        history_dropout: 0.5}
# MoCapAct's evaluation: 100 episodes per clip snippet, 500 steps, dropout on (--nodeterministic).
rollout: {episodes_per_clip: 100, max_steps: 500, dropout: true, batch_size: 64, workers: 8}
