# Rehearsal: the paper scale's code path and settings on a stand-in of the MoCapAct release
# (`make standin`: the smoke scale's embedded rollouts in the release's layout, all 2868 columns), with
# the step counts cut so that `make figures SCALE=rehearsal` runs end to end on a CPU (CI runs it).
# Everything else is params/paper.yaml's: the 57 M GPT, its loss, dropout, batch, optimiser, schedule
# and evaluation (500-step episodes, dropout on).
scale: rehearsal
data:
  mocapact_dir: runs/smoke/standin   # small/ and large/ in the release's layout
  mocap_file: runs/smoke/standin/mocap.h5
  experts_dir: null                  # no MoCapAct clip experts in a stand-in: prompts are replayed
train:
  budget: 2              # pretraining and every from-scratch run 2 steps, fine-tuning 1 (paper: 2 M, 400 K)
  common: {preset: paper, batch_size: 256, lr: 3.0e-6, schedule: constant, warmup: 0,
           weight_decay: 0.1, grad_clip: 1.0, loss: gaussian_nll, upsample: true, val_interval: 5,
           val_windows: 256, checkpoint_interval: 5, log_interval: 1, threads: 2}
  pretrain: {data: large, loss: mse}
  finetune: {data: small, lr: 3.0e-7}
  scratch: {data: large}
rollout: {episodes_per_clip: 1, max_steps: 500, dropout: true, batch_size: 8, workers: 2}
study: {seeds: [0], ablation_seeds: [0], jobs: 1, train_prompts: 1, val_prompts: 1, pushes: [20],
        curve_prompts: 1, push_seconds: 0.6, long_seconds: 4.0, stress_prompts: 1, continuation_seconds: 0.6,
        scaling_rollouts: [1, 2, 4], finetune_rollouts: [1, 2],
        gain_windows: 8,          # 56 backward passes of the 57 M GPT per model: 8 windows, not 256
        offline_windows: 64,      # the history study's offline errors: forward passes of the 57 M GPT
        context_cuts: [16]}       # the history study's path (a cut, its tables, the report), not its runs: CI's time
calibration:
  jobs: 1
  watch: {steps: 2}
  points:
    - {regime: finetune, data: small, steps: 1}
