# Default scale: the embedded study on a laptop CPU, with a dataset the project simulates itself.
scale: default
data:
  # Mostly stepping, as MoCapAct's clips mostly locomote: the stepping families whose expert keeps >= 80 %
  # of noisy rollouts up on every behaviour the dataset draws (figures/locomotion_quality.md and, as
  # collection resamples them, figures/expert_quality.md), 8 + 3 behaviours each, and three whole-body
  # in-place families, 2 + 1 each (the arm, head and trunk ones end at the cap for every model). Side step
  # and march with a gesture pass make locomotion (72/88, 77/88) but not once resampled (43/64, 48/64).
  families: [march, turn, walk, squat, weight_shift, combo]
  train_per_family: 8     # 24 training stepping behaviours (+ 6 in-place)
  val_per_family: 3       # 9 held-out stepping behaviours (+ 3 in-place)
  in_place_per_family: [2, 1]
  duration: [6.0, 10.0]
  small_rollouts: 2       # Small: S = R = 2 per snippet, the first of Large's
  large_rollouts: 20      # Large: S = R = 20 (10 x Small, as MoCapAct's 10/10 vs 100/100)
  noise: 0.1
  quality_rollouts: 3     # noisy 10-s rollouts per in-place behaviour in the expert-quality table;
  locomotion_quality_rollouts: 8  # per stepping one 8: a family's 11 x 8 = 88 decide whether it ships
  seed: 0
  workers: 2
# Training: MoCapAct's GPT at laptop size (micro: 4 layers, 4 heads, width 128, 0.83 M parameters).
# MoCapAct's own recipe (dropout 0.1, lr 3e-6, no schedule, millions of steps) is meant for 57 M
# parameters on GPUs; at this size a GPT needs no dropout and lr 1e-3 with warm-up and cosine decay
# (`make calibrate`, figures/calibration.md: dropout 0.1 with lr 3e-4 under-fits in a short budget, val MSE
# 0.00157, the worst; fine-tuning at lr 1e-3 beats 3e-4, 0.00134 vs 0.00170).
# The budget rule is the paper's: pretraining and every from-scratch run take N steps, fine-tuning N/5.
# N comes from `make calibrate` (figures/calibration_budget.md): the smallest N at which Small's validation
# MSE has stopped improving while Large's still improves, among those whose study trains within 30 min.
# Pretraining runs alone (2 threads); the other runs train study.jobs at a time with one thread each.
train:
  budget: 1200
  common: {preset: micro, dropout: 0.0, batch_size: 64, lr: 1.0e-3, schedule: cosine,
           warmup: 100, min_lr_ratio: 0.1, weight_decay: 0.1, val_interval: 200, val_windows: 2048,
           checkpoint_interval: 250, obs_var_floor: 1.0e-4, threads: 1}
  pretrain: {data: large, threads: 2}
  finetune: {data: small, lr: 1.0e-3, freeze: none}
  scratch: {data: large}                    # Large, Small, the memoryless model and the scaling curve
# Motion completion (MoCapAct's protocol): random start frame, 32 expert prompt steps, then the policy
# until it falls or 500 steps (15 s, prompt included).
rollout: {max_steps: 500, batch_size: 64, workers: 2, seed: 0}
# The study: seeds, and the two evaluation protocols (the paper's, above, and a stress protocol).
study:
  seeds: [0, 1, 2]
  ablation_seeds: [0]
  jobs: 2
  train_prompts: 1          # 30 training behaviours x 1 prompt x 3 seeds = 90 episodes per model
  val_prompts: 4            # 12 validation behaviours x 4 prompts x 3 seeds = 144 episodes per model
  pushes: [10, 20, 30]      # N·s on the pelvis (70 kg: 0.14-0.43 m/s); the expert stands 77 % at 20
  push_seconds: 3.0
  long_seconds: 60.0
  long_noise: 0.2           # with 0.1 every learned policy stood 60 s (the expert 17 %)
  stress_prompts: 1         # 42 behaviours x 3 seeds = 126 episodes per model and push
  continuation_seconds: 3.0
  # The data-scaling curve, rollouts per snippet (Small 4, Large 40): 20x in transitions from scratch,
  # and HMG fine-tuned on 1/4, 1/2 and all of Small.
  scaling_rollouts: [2, 4, 10, 20, 40]
  finetune_rollouts: [1, 2, 4]
# make calibrate: one seed per point, the remaining train parameters as above.
calibration:
  jobs: 2
  budgets: [600, 1200, 2400]
  minutes: 30
  push: 20.0
  prompts: 2
  points:
    - {regime: scratch, data: small, lr: 1.0e-3, dropout: 0.0, steps: 600}
    - {regime: scratch, data: small, lr: 1.0e-3, dropout: 0.0, steps: 1200}
    - {regime: scratch, data: small, lr: 3.0e-4, dropout: 0.1, steps: 1200}
    - {regime: scratch, data: small, fraction: 0.25, lr: 1.0e-3, dropout: 0.0, steps: 2000}
    - {regime: scratch, data: small, fraction: 0.5, lr: 1.0e-3, dropout: 0.0, steps: 2000}
    - {regime: finetune, data: small, lr: 1.0e-3, dropout: 0.0, steps: 600}
    - {regime: finetune, data: small, lr: 3.0e-4, dropout: 0.0, steps: 600}
    - {regime: finetune, data: small, lr: 1.0e-3, dropout: 0.0, steps: 1200}
    - {regime: scratch, data: large, lr: 1.0e-3, dropout: 0.0, steps: 1000}
    - {regime: scratch, data: large, lr: 1.0e-3, dropout: 0.0, steps: 2000}
