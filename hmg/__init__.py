"""hmg: pretrain a GPT on humanoid observations, fine-tune it on actions, and evaluate it in MuJoCo.

The code map, one sub-package per stage of the pipeline; each imports only from the stages above it
in this list (tests/test_layout.py checks it):

    stage              package           command (python -m hmg VERB)    make target
    -----------------  ----------------  ------------------------------  ---------------------------
    files, parameters  io, paths,        -                               -
                       config, seeding
    data format        mocapact/         inspect DIR                     -
    embedded dataset   sim/              data, locomotion, standin       data, locomotion, standin
    learning           learn/            train REGIME, model             pretrain, models, ablation
    evaluation         evaluate/         evaluate                        durability, metrics
    the study          study/            calibrate                       figures (notebooks/), calibrate
    benchmarks         bench/            bench, bench-stream DIR...,     bench, bench-stream,
                                         gpu-check                       gpu-check

`sim` and `learn` are siblings: the embedded dataset is written in MoCapAct's format and training
reads that format, so neither needs the other. docs/ explains what the code cites: the data layout,
the expert, the protocols, and the decision log.
"""

__version__ = "0.1.0"
