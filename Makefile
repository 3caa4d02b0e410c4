# hmg: every expensive step is a file target, so nothing reruns needlessly.
#   make            environment + the embedded default study: data, models, evaluation, metrics
#   make test       the test suite
#   make data SCALE=smoke|default|paper [MOCAPACT=DIR]
SCALE    ?= default
PY       := .venv/bin/python
RUNS     := runs/$(SCALE)
ENV      := .venv/.installed
# What each step's outputs depend on (the collection also fingerprints its own code and settings).
DATA_SRC := $(addprefix hmg/,layout.py humanoid.py balance.py clips.py expert.py collect.py h5layout.py config.py)
TRAIN_SRC := $(addprefix hmg/,model.py train.py data.py)
MODELS   := $(RUNS)/models
TRAIN    := $(PY) -m hmg.train
export MUJOCO_GL ?= egl

.PHONY: all env test data models evaluate metrics bench lock clean-data
.DELETE_ON_ERROR:

all: data models evaluate metrics

env: $(ENV)
$(ENV): environment.lock pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install --quiet --requirement environment.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation --editable .
	touch $@

test: $(ENV)
	$(PY) -m pytest

# The collection resumes where a killed run stopped, and rebuilds when its parameters or code change.
data: $(RUNS)/data/.done
$(RUNS)/data/.done: $(ENV) params/$(SCALE).yaml $(DATA_SRC)
	$(PY) -m hmg.collect $(SCALE) $(if $(MOCAPACT),--mocapact-dir $(MOCAPACT))
	touch $@

# Benchmarks (run alone on an idle machine): collection vs raw physics, cache vs HDF5 reading.
# The paper's models: HMG (pretrain on Large observations, fine-tune on Small), the two from-scratch
# baselines MoCapAct-Large and MoCapAct-Small, and HMG on 1/4 and 1/2 of Small. Each run resumes.
PRETRAIN := $(MODELS)/pretrain-large-s0/record.json
# Models follow the data's fingerprint (rewritten only when the data really changes), not .done.
RUN_DEPS := params/$(SCALE).yaml $(TRAIN_SRC) $(RUNS)/DATA_FINGERPRINT
$(RUNS)/DATA_FINGERPRINT: $(RUNS)/data/.done ;
models: $(PRETRAIN) $(MODELS)/finetune-small-s0/record.json $(MODELS)/scratch-large-s0/record.json \
        $(MODELS)/scratch-small-s0/record.json $(MODELS)/finetune-small-f0.25-s0/record.json \
        $(MODELS)/finetune-small-f0.5-s0/record.json
$(PRETRAIN): $(RUN_DEPS)
	$(TRAIN) pretrain --scale $(SCALE) --data large --out $(@D)
$(MODELS)/scratch-%-s0/record.json: $(RUN_DEPS)
	$(TRAIN) scratch --scale $(SCALE) --data $* --out $(@D)
$(MODELS)/finetune-small-s0/record.json: $(PRETRAIN)
	$(TRAIN) finetune --scale $(SCALE) --data small --init $(<D) --out $(@D)
$(MODELS)/finetune-small-f%-s0/record.json: $(PRETRAIN)
	$(TRAIN) finetune --scale $(SCALE) --data small --fraction $* --init $(<D) --out $(@D)

# Motion completion of every model on training and validation behaviours, and the expert itself (Real).
EVAL        := $(RUNS)/evaluation
EVAL_MODELS := HMG:finetune-small-s0 MoCapAct-Large:scratch-large-s0 MoCapAct-Small:scratch-small-s0 \
               HMG-quarter:finetune-small-f0.25-s0 HMG-half:finetune-small-f0.5-s0
define eval_rule
$(EVAL)/$(1)-%.npz: $(MODELS)/$(2)/record.json hmg/rollout.py
	$(PY) -m hmg.rollout --scale $(SCALE) --model $(MODELS)/$(2) --name $(1) --split $$* --out $$@ --quiet
endef
$(foreach m,$(EVAL_MODELS),$(eval $(call eval_rule,$(word 1,$(subst :, ,$(m))),$(word 2,$(subst :, ,$(m))))))
$(EVAL)/expert-%.npz: $(RUNS)/DATA_FINGERPRINT hmg/rollout.py
	$(PY) -m hmg.rollout --scale $(SCALE) --name expert --split $* --out $@ --quiet
EVAL_FILES  := $(foreach m,expert $(foreach p,$(EVAL_MODELS),$(word 1,$(subst :, ,$(p)))),$(EVAL)/$(m)-train.npz $(EVAL)/$(m)-val.npz)
evaluate: $(EVAL_FILES)

# Episode-length box plots and tables, durability, motion prediction scores (FID/ADE/FDE/DIV).
FIGURES := $(if $(filter default,$(SCALE)),figures,$(RUNS)/figures)
metrics: $(FIGURES)/prediction_scores_val.md
$(FIGURES)/prediction_scores_val.md: $(EVAL_FILES) hmg/metrics.py hmg/plots.py
	$(PY) -m hmg.metrics --scale $(SCALE)

# Benchmarks (run alone on an idle machine): collection vs raw physics, cache vs HDF5 reading,
# training throughput, and batched motion completion with the scale's MoCapAct-Large model.
bench: $(RUNS)/data/.done $(MODELS)/scratch-large-s0/record.json
	$(PY) -m hmg.bench --data $(RUNS)/data/large --policy $(MODELS)/scratch-large-s0
	$(PY) -m hmg.bench_train $(RUNS)/data/large

# Regenerate environment.lock from requirements.in (pip-tools in a throw-away environment).
lock:
	python3 -m venv /tmp/hmg-lock && /tmp/hmg-lock/bin/pip install --quiet pip-tools
	/tmp/hmg-lock/bin/pip-compile --strip-extras --allow-unsafe --no-header \
	    --output-file environment.lock requirements.in

clean-data:
	rm -rf $(RUNS)/clips $(RUNS)/data $(RUNS)/DATA_FINGERPRINT
