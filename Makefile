# hmg: every expensive step is a file target, so nothing reruns needlessly.
#   make                 the environment, then the default study: every figure and table (make figures)
#   make extras          the study with the analyses beyond the paper's (the default scale leaves them out)
#   make extras-NAME     the study with one of them (history, contexts, reduced_observations, history_dropout, rival, scaling)
#   make test            lint, format check and the test suite (it also executes every notebook at smoke scale)
#   make figures SCALE=smoke|default|rehearsal|paper [SEEDS=0,1,2] [MOCAPACT=DIR]
#   make help            all targets
SCALE    ?= default
PY       := .venv/bin/python
RUNS     := runs/$(SCALE)
ENV      := .venv/.installed
# What the data depends on: the code that hmg.sim.collect fingerprints (GENERATING_CODE) and the params.
DATA_SRC := hmg/config/data.py hmg/mocapact/dataset.py hmg/mocapact/h5.py hmg/mocapact/layout.py $(wildcard hmg/sim/*.py)
ifeq ($(wildcard params/$(SCALE).yaml),)
$(error SCALE=$(SCALE): no params/$(SCALE).yaml, expected one of $(basename $(notdir $(wildcard params/*.yaml))))
endif
export MUJOCO_GL ?= egl
export MPLBACKEND ?= Agg

.PHONY: all help env test data standin locomotion pretrain models ablation durability history metrics qualitative figures \
        extras \
        calibrate lab \
        verify divergence \
        bench bench-levers bench-stream gpu-check lock clean clean-data
.DELETE_ON_ERROR:

all: figures

help:
	@echo "make env | test | data | standin | locomotion | pretrain | models | ablation | durability | history | metrics |"
	@echo "     qualitative |"
	@echo "     figures (the study) | extras (the study with the analyses beyond the paper's) | extras-NAME (with one of them) |"
	@echo "     calibrate (the recipe sweep) | verify [REFERENCE=DIR] (a rerun against the"
	@echo "     committed figures) | divergence | lab (JupyterLab) | bench | bench-levers (training steps/s) | lock |"
	@echo "     bench-stream DIRS=\"DIR ...\" [WORKERS=\"1 2 4\"] [STREAM_TMP=DIR] (window-cache build GB/s and peak RSS) |"
	@echo "     clean | clean-data | gpu-check (the paper-scale GPT on one GPU: make gpu-check [PY=python3] [GPU_ARGS=...])"
	@echo "variables: SCALE=smoke|default|rehearsal|paper (now $(SCALE)), SEEDS=0,1,2, MOCAPACT=DIR (paper scale),"
	@echo "     EXTRAS=all|NAME,NAME (the analyses beyond the paper's: $(EXTRA_NAMES); now '$(EXTRAS)')"

env: $(ENV)
$(ENV): environment.lock pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install --quiet --requirement environment.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation --editable .
	touch $@

test: $(ENV)
	$(PY) -m ruff check hmg tests notebooks
	$(PY) -m ruff format --check hmg tests notebooks
	$(PY) -m pytest -n auto

# The collection resumes where a killed run stopped, and rebuilds when its parameters or code change.
data: $(RUNS)/data/.done
$(RUNS)/data/.done: $(ENV) params/$(SCALE).yaml $(DATA_SRC)
	$(PY) -m hmg progress start data --scale $(SCALE)
	$(PY) -m hmg data --scale $(SCALE) $(if $(MOCAPACT),--mocapact-dir $(MOCAPACT))
	$(PY) -m hmg progress done data --scale $(SCALE)
	touch $@

# A stand-in of the MoCapAct release: a scale's embedded rollouts in the release's layout, all 2868 columns
# (runs/<scale>/standin/; the rehearsal reads the smoke scale's). Larger ones for the streaming
# measurements: make standin STANDIN_ARGS="--copies 4 --repeat 10 --out DIR".
STANDIN_FROM := $(if $(filter rehearsal,$(SCALE)),smoke,$(SCALE))
STANDIN      := runs/$(STANDIN_FROM)/standin/.done
standin: $(STANDIN)
$(STANDIN): runs/$(STANDIN_FROM)/data/.done hmg/sim/standin.py
	$(PY) -m hmg standin --scale $(STANDIN_FROM) $(STANDIN_ARGS)
	touch $@
ifeq ($(SCALE),rehearsal)
runs/smoke/data/.done: $(ENV) params/smoke.yaml $(DATA_SRC)
	$(MAKE) data SCALE=smoke
$(RUNS)/data/.done: $(STANDIN)
endif

# The study, notebook by notebook (papermill, headless). Each executed notebook is a file target under
# runs/<scale>/notebooks/; its steps reuse what earlier runs left (finished training runs, saved
# evaluation records), so a second `make figures` reruns nothing. A copy to read goes beside the figures
# (figures/notebooks/ for the default scale, committed: `python -m hmg publish`).
# The analyses beyond the paper's (hmg.config.EXTRA_ANALYSES: the history study, its arms, the rival IDM-Large,
# the scaling curve's other sizes from scratch) run where EXTRAS names them (all: every one): by default where
# the scale's study.extras is not false (not the default scale). `make extras` runs the whole study with them all,
# `make extras-NAME` with one, on the same runs. A change of EXTRAS reruns the notebooks from 03 on (their stamp),
# which reuse every finished run and saved evaluation.
NB_DIR      := $(RUNS)/notebooks
EXTRA_NAMES := history contexts reduced_observations history_dropout rival scaling
HISTORY     := history contexts reduced_observations history_dropout
comma       := ,
space       := $(subst ,, )
EXTRAS      ?= $(if $(shell grep -E '^ +extras: *false' params/$(SCALE).yaml),,all)
EXTRA_LIST  := $(sort $(subst $(comma), ,$(EXTRAS)))
ifneq ($(filter-out all $(EXTRA_NAMES),$(EXTRA_LIST)),)
$(error EXTRAS=$(EXTRAS): expected all or names of $(EXTRA_NAMES), separated by commas)
endif
WITH_06   := $(if $(filter all $(HISTORY),$(EXTRA_LIST)),06_history)
NOTEBOOKS := 01_data 02_pretrain 03_models 04_dataset_size 05_durability $(WITH_06) 07_metrics 08_qualitative
MODE      := $(RUNS)/.extras-$(if $(EXTRA_LIST),$(subst $(space),+,$(EXTRA_LIST)),off)
# --log-output: the notebooks' status lines (which run trains or evaluates, its step, the time left) reach the terminal
PAPERMILL := $(PY) -m papermill -k python3 --execution-timeout 7200 --log-output
NB_PARAMS  = -p scale $(SCALE) -p progress False \
             $(if $(filter all,$(EXTRA_LIST)),-p extras True,$(if $(EXTRA_LIST),-y "extras: [$(subst $(space),$(comma)$(space),$(EXTRA_LIST))]",-p extras False)) \
             $(if $(SEEDS),-y "seeds: [$(SEEDS)]")
# The notebooks run on every module but the command line, the benchmarks, the recipe sweep, the rerun check and
# the publishing of executed notebooks.
NB_SRC    := $(filter-out hmg/__main__.py hmg/cli/% hmg/bench/% hmg/study/calibrate.py hmg/study/verify.py \
                          hmg/study/publish.py,$(wildcard hmg/*.py hmg/*/*.py))
$(MODE):
	@mkdir -p $(@D) && rm -f $(RUNS)/.extras-* && touch $@
$(NB_DIR)/%.ipynb: notebooks/%.ipynb params/$(SCALE).yaml $(NB_SRC) | $(ENV)
	@mkdir -p $(@D)
	$(PY) -m hmg progress start $* --scale $(SCALE) --steps data $(NOTEBOOKS)
	HMG_MAKE_PLAN=$(@D)/.make_plan.json $(PAPERMILL) $< $(@D)/.$*.tmp.ipynb $(NB_PARAMS) \
	    && mv $(@D)/.$*.tmp.ipynb $@ || { rm -f $(@D)/.$*.tmp.ipynb; exit 1; }
	$(PY) -m hmg progress done $* --scale $(SCALE)
	$(PY) -m hmg publish $@ --scale $(SCALE)
# The data, the pretraining and the filmstrips (HMG and MoCapAct-Large only) are the same whatever EXTRAS says, so
# the stamp is not theirs; 08 waits for 05's records (order-only) without rerunning when 05 reruns.
$(foreach n,$(filter-out 01_data 02_pretrain 08_qualitative,$(NOTEBOOKS)),$(NB_DIR)/$(n).ipynb): $(MODE)
$(NB_DIR)/01_data.ipynb: $(RUNS)/data/.done
$(NB_DIR)/02_pretrain.ipynb: $(NB_DIR)/01_data.ipynb
$(NB_DIR)/03_models.ipynb: $(NB_DIR)/02_pretrain.ipynb
$(NB_DIR)/04_dataset_size.ipynb: $(NB_DIR)/03_models.ipynb
$(NB_DIR)/05_durability.ipynb: $(NB_DIR)/03_models.ipynb
$(NB_DIR)/06_history.ipynb: $(NB_DIR)/03_models.ipynb
$(NB_DIR)/07_metrics.ipynb: $(NB_DIR)/04_dataset_size.ipynb $(NB_DIR)/05_durability.ipynb \
                            $(if $(WITH_06),$(NB_DIR)/06_history.ipynb)
$(NB_DIR)/08_qualitative.ipynb: $(RUNS)/data/.done | $(NB_DIR)/05_durability.ipynb

pretrain:    $(NB_DIR)/02_pretrain.ipynb
models:      $(NB_DIR)/03_models.ipynb
ablation:    $(NB_DIR)/04_dataset_size.ipynb
durability:  $(NB_DIR)/05_durability.ipynb
history:     $(NB_DIR)/06_history.ipynb
metrics:     $(NB_DIR)/07_metrics.ipynb
qualitative: $(NB_DIR)/08_qualitative.ipynb
figures:     $(foreach n,$(NOTEBOOKS),$(NB_DIR)/$(n).ipynb)
extras:
	$(MAKE) figures EXTRAS=all
extras-%:
	$(MAKE) figures EXTRAS=$*

# Every locomotion family with the stepping expert it ships with, measured without writing a dataset
# (figures/locomotion_quality.*; a family that passes goes into params/<scale>.yaml, which lists what ships);
# beside it the force-aware expert on every family and the plain one on the side step
# (figures/locomotion_quality_<expert>.*).
locomotion: $(ENV)
	$(PY) -m hmg locomotion --scale $(SCALE)
	$(PY) -m hmg locomotion --scale $(SCALE) --expert force_aware
	$(PY) -m hmg locomotion --scale $(SCALE) --families side_step --expert plain

# The sweep that chose the scale's stopping rule and fine-tuning recipe (figures/calibration*.*; finished runs are reused).
calibrate: $(RUNS)/data/.done
	$(PY) -m hmg calibrate --scale $(SCALE)

# Did a rerun reproduce the study? The scale's figures against the committed ones (the default scale: git HEAD) or
# REFERENCE=DIR: verdicts, intervals, byte-identical files, and where the data of the two machines parts. It exits
# non-zero when a verdict differs.
verify: $(ENV)
	$(PY) -m hmg verify --scale $(SCALE) $(if $(REFERENCE),--reference $(REFERENCE))

# How far a last-bit difference in the state travels in the expert's rollouts (figures/divergence.*).
divergence: $(RUNS)/data/.done
	$(PY) -m hmg divergence --scale $(SCALE)

# JupyterLab on the project (the same kernel and package): the templates in notebooks/, the committed default
# study as it ran in figures/notebooks/.
lab: $(ENV)
	$(PY) -m jupyter lab --notebook-dir=. $(if $(filter 0,$(shell id -u)),--allow-root)

# Benchmarks (run alone on an idle machine): collection vs raw physics, cache vs HDF5 reading,
# training throughput, and batched motion completion with the scale's MoCapAct-Large model.
bench: $(NB_DIR)/03_models.ipynb bench-levers
	$(PY) -m hmg bench --data $(RUNS)/data/large --policy $(RUNS)/models/scratch-large-s0

# What buys the study's training steps per second (validation interval and windows, threads, runs at once, torch.compile):
# short runs of MoCapAct-Large's recipe on the scale's data (<figures>/bench_levers.*; a few minutes).
bench-levers: $(RUNS)/data/.done
	$(PY) -m hmg bench-levers --scale $(SCALE)

# The window cache's build over whole directories of clip files (e.g. MoCapAct Small and Large): a fresh cache
# of each in a child process, its input GB, wall s, GB/s and peak RSS, as a markdown table and a JSON line.
# STREAM_TMP (default: the system temp dir) needs room for a tenth of the input; run it alone on an idle machine.
bench-stream: $(ENV)
	@test -n "$(DIRS)" || { echo 'usage: make bench-stream DIRS="DIR ..." [WORKERS="1 2 4"] [STREAM_TMP=DIR]'; exit 2; }
	$(PY) -m hmg bench-stream $(DIRS) $(if $(WORKERS),--workers $(WORKERS)) $(if $(STREAM_TMP),--tmp $(STREAM_TMP)) $(if $(EVICT),--evict)

# The paper-scale GPT on one GPU, in one command of a few minutes (python -m hmg gpu-check --help): training
# steps/s in fp32 and bf16, eager and compiled, batched control steps/s, peak GPU memory and the verdict on
# the 107 steps/s goal, as a markdown table and $OUT/gpu-check.json (runs/gpu-check.json where OUT is unset).
# It needs no .venv and builds nothing, so it runs on a bare GPU machine whose python3 has torch:
# `make gpu-check PY=python3` there (or `python3 -m hmg gpu-check`); where .venv is missing it takes python3
# anyway. Without MuJoCo and dm_control there, the control row says skipped. GPU_ARGS passes options on.
gpu-check: PY = $(if $(wildcard .venv/bin/python),.venv/bin/python,python3)
gpu-check:
	$(PY) -m hmg gpu-check $(GPU_ARGS)

# Regenerate environment.lock from requirements.in (pip-tools in a throw-away environment).
lock:
	python3 -m venv /tmp/hmg-lock && /tmp/hmg-lock/bin/pip install --quiet pip-tools
	/tmp/hmg-lock/bin/pip-compile --strip-extras --allow-unsafe --no-header \
	    --output-file environment.lock requirements.in

# Executed notebooks and evaluation records (training runs and data stay), and every temporary that a killed run
# left anywhere under runs/ (a live run's are kept); clean-data: the data too.
clean:
	rm -rf $(RUNS)/notebooks $(RUNS)/evaluation
	$(if $(wildcard $(PY)),$(PY) -c "from hmg.io import reclaim_temporaries; reclaim_temporaries('runs', recursive=True)")

clean-data:
	rm -rf $(RUNS)/clips $(RUNS)/data $(RUNS)/DATA_FINGERPRINT
