# Default scale: the embedded study on a laptop CPU, with a dataset the project simulates itself.
scale: default
data:
  # Mostly stepping, as MoCapAct's clips mostly locomote: the stepping families whose expert keeps >= 80 %
  # of noisy rollouts up on every behaviour the dataset draws (figures/locomotion_quality.md and, as
  # collection resamples them, figures/expert_quality.md), 8 + 3 behaviours each, and three whole-body
  # in-place families, 2 + 1 each (the arm, head and trunk ones end at the cap for every model). Side step
  # and march with a gesture pass make locomotion (72/88, 77/88) but not once resampled (43/64, 48/64).
  families: [march, turn, walk, squat, weight_shift, combo]
  train_per_family: 4     # 12 training stepping behaviours (+ 6 in-place): a Large that a run trains through to
                          # its best within a working session (docs/decision-log.md, 2026-12-24)
  val_per_family: 3       # 9 held-out stepping behaviours (+ 3 in-place)
  in_place_per_family: [2, 1]
  duration: [6.0, 10.0]
  small_rollouts: 1       # Small: S = R = 1 per snippet, the first of Large's (`make calibrate`: at S = R = 2
                          # Small from scratch still improved at step 1600; at 1 it stops by patience near 1300)
  large_rollouts: 10      # Large: S = R = 10 (10 x Small, as MoCapAct's 10/10 vs 100/100)
  noise: 0.1
  quality_rollouts: 3     # noisy 10-s rollouts per in-place behaviour in the expert-quality table;
  locomotion_quality_rollouts: 8  # per stepping one 8: a family's 11 x 8 = 88 decide whether it ships
  seed: 0
  workers: auto
# Training: MoCapAct's GPT at laptop size (tiny: 4 layers, 4 heads, width 64, 0.22 M parameters; the micro
# preset's width 128 made five runs on Large, trained to their best, five to seven core-hours: docs/decision-log.md).
# MoCapAct's own recipe (dropout 0.1, lr 3e-6, no schedule, millions of steps) is meant for 57 M
# parameters on GPUs; at this size a GPT needs no dropout and lr 1e-3 (`make calibrate`, figures/calibration.md).
# Every run: linear warm-up, then a constant rate, validated every 50 steps on 1024 fixed windows; it stops by
# the rule that `make calibrate` chose on pretraining's and MoCapAct-Large's curves (figures/calibration_stopping.md):
# patience 4, once a straight line through the last half's validation MSE against log(step) predicts less than
# 3 % more by 1.5 x the steps. The cap of 48000 steps is twice the calibration's latest stop (23800); a run that
# reaches it says so in the models tables. The best checkpoint is the one evaluated. Each run keeps its weights at
# steps 50 · 2^k for the closed-loop learning curves. Runs train study.jobs at a time, 1 thread each, the
# longest first.
train:
  common: {preset: tiny, dropout: 0.0, batch_size: 64, lr: 1.0e-3, schedule: constant, warmup: 100,
           weight_decay: 0.1, val_interval: 50, val_windows: 1024, patience: 4, patience_trend: 0.03,
           snapshot_from: 50, checkpoint_interval: 250, obs_var_floor: 1.0e-4, threads: 1, steps: 48000}
  pretrain: {data: large}
  finetune: {data: small, lr: 3.0e-4, warmup: 20, freeze: none, head_first: 0}
  # make calibrate: the longest mean episode on the training behaviours (figures/calibration_candidates.md):
  # full fine-tuning at lr 3e-4 (5.80 s over 3 seeds, sd 1.71; LP-FT 5.47, lr 1e-3 5.21, the head alone 3.85)
  scratch: {data: large}                    # Large, Small, the memoryless model and the scaling curve
# Motion completion (MoCapAct's protocol): random start frame, 32 expert prompt steps, then the policy
# until it falls or 500 steps (15 s, prompt included).
rollout: {max_steps: 500, batch_size: 64, workers: auto, seed: 0}
# The study: seeds, and the two evaluation protocols (the paper's, above, and a stress protocol).
study:
  seeds: [0, 1, 2, 3, 4]    # HMG and MoCapAct-Small, the two sides of data_efficiency
  large_seeds: [0, 1, 2, 3, 4]
  pretrain_seeds: [0, 1]    # HMG seed s fine-tunes from pretraining run s mod 2
  ablation_seeds: [0, 1]
  jobs: auto
  train_prompts: 2          # 18 training behaviours x 2 prompts x 5 seeds = 180 episodes per model
  val_prompts: 4            # 12 validation behaviours x 4 prompts x 5 seeds = 240 episodes per model
  curve_prompts: 1          # the closed-loop curves: 12 episodes per checkpoint and seed
  pushes: [10, 20, 30]      # N·s on the pelvis (70 kg: 0.14-0.43 m/s); the expert stands 77 % at 20
  push_seconds: 3.0
  long_seconds: 60.0
  long_noise: 0.2           # with 0.1 every learned policy stood 60 s (the expert 17 %)
  stress_prompts: 1         # 42 behaviours x 3 seeds = 126 episodes per model and push
  continuation_seconds: 3.0
  # The data-scaling curve, rollouts per snippet (Small 2, Large 20; 0.5: the first rollout of every other
  # snippet): 40x in transitions from scratch, and HMG fine-tuned on 1/4, 1/2 and all of Small.
  scaling_rollouts: [0.5, 1, 2, 10, 20]
  finetune_rollouts: [0.5, 1, 2]
  scaling_stress: false      # the curve on the paper's protocol; the stress protocol on the claims' models only
  # make: the paper's analyses alone; the others one target each (make extras-history, -contexts,
  # -reduced_observations, -history_dropout, -rival, -scaling), make extras all of them (EXTRAS=all).
  extras: false
  # Does the history help? The GPT on Large at contexts 1 (Memoryless-Large), 4, 16 (one seed each) and 32
  # (MoCapAct-Large), and MoCapAct-Large cut to 1, 4 and 16 without training; the memoryless GPT, MoCapAct-Large
  # and HMG again without actuator_activation (the filtered past actions); MoCapAct-Large with half its training
  # positions blind to their past (history dropout 0.5, ChauffeurNet's rate, fixed before any run).
  context_lengths: [1, 4, 16, 32]
  context_seeds: [0]
  context_cuts: [1, 4, 16]
  reduced_observations: no_activation
  history_dropout: 0.5
# make calibrate (figures/calibration*.md): every candidate at three seeds that the study does not use; the
# pretraining runs and the runs from scratch trained on past their best (they wait as many steps again as they
# took to their best) so that the candidate stopping rules can be replayed on their validation curves; the
# rules and the choices were fixed before the runs (docs/decision-log.md, 2026-12-23).
calibration:
  jobs: auto
  seeds: [100, 101, 102]
  pretrain_seeds: [100, 101]  # fine-tuning seed 102 starts from pretraining run 100, as in the study (s mod 2)
  prompts: 3                # closed loop on the 18 training behaviours, 3 prompts each
  watch: {patience: 4, patience_share: 1.0, steps: 36000}  # 1.5 x 24000: checks any stop by step 24000
  pretrain_watch: {steps: 5000}  # the tiny GPT's pretraining creeps on by < 0.1 % per 1000 steps
  stopping:
    - {patience: 4}
    - {patience: 8}
    - {patience: 4, patience_share: 0.25}
    - {patience: 4, patience_share: 0.5}
    - {patience: 4, patience_progress: 0.01}
    - {patience: 4, patience_progress: 0.02}
    - {patience: 4, patience_trend: 0.03}   # the last half's trend predicts < 3 % (the check's tolerance) by 1.5 x
  tolerance: 0.03
  points:
    # Each point names the settings its family varies, so that it keeps its meaning once the scale's recipe
    # takes the choice. (At the micro preset a second rate for Large bought no steps: docs/decision-log.md.)
    - {regime: scratch, data: large, lr: 1.0e-3, seeds: [100, 101]}  # MoCapAct-Large: curves for the stopping rule
    - {regime: finetune, data: small, lr: 1.0e-3, head_first: 0}  # full fine-tuning at two rates
    - {regime: finetune, data: small, lr: 3.0e-4, head_first: 0}
    - {regime: finetune, data: small, freeze: trunk, head_first: 0}  # the new head alone
    - {regime: finetune, data: small, head_first: 200}  # LP-FT: the head, then everything
