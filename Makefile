# hmg: every expensive step is a file target, so nothing reruns needlessly.
#   make                 the environment, then the default study: every figure and table (make figures)
#   make test            lint, format check and the test suite (it also executes every notebook at smoke scale)
#   make figures SCALE=smoke|default|paper [SEEDS=0,1,2] [MOCAPACT=DIR]
#   make help            all targets
SCALE    ?= default
PY       := .venv/bin/python
RUNS     := runs/$(SCALE)
ENV      := .venv/.installed
# What the data depends on: the code that hmg.sim.collect fingerprints (GENERATING_CODE) and the params.
DATA_SRC := hmg/config.py $(wildcard hmg/mocapact/*.py hmg/sim/*.py)
ifeq ($(wildcard params/$(SCALE).yaml),)
$(error SCALE=$(SCALE): no params/$(SCALE).yaml, expected one of $(basename $(notdir $(wildcard params/*.yaml))))
endif
export MUJOCO_GL ?= egl
export MPLBACKEND ?= Agg

.PHONY: all help env test data locomotion pretrain models ablation durability metrics qualitative figures calibrate lab \
        bench lock clean clean-data
.DELETE_ON_ERROR:

all: figures

help:
	@echo "make env | test | data | locomotion | pretrain | models | ablation | durability | metrics | qualitative |"
	@echo "     figures (all of the study) | calibrate (the recipe sweep) | lab (JupyterLab) | bench | lock |"
	@echo "     clean | clean-data"
	@echo "variables: SCALE=smoke|default|paper (now $(SCALE)), SEEDS=0,1,2, MOCAPACT=DIR (paper scale)"

env: $(ENV)
$(ENV): environment.lock pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install --quiet --requirement environment.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation --editable .
	touch $@

test: $(ENV)
	$(PY) -m ruff check hmg tests
	$(PY) -m ruff format --check hmg tests
	$(PY) -m pytest

# The collection resumes where a killed run stopped, and rebuilds when its parameters or code change.
data: $(RUNS)/data/.done
$(RUNS)/data/.done: $(ENV) params/$(SCALE).yaml $(DATA_SRC)
	$(PY) -m hmg data --scale $(SCALE) $(if $(MOCAPACT),--mocapact-dir $(MOCAPACT))
	touch $@

# The study, notebook by notebook (papermill, headless). Each executed notebook is a file target under
# runs/<scale>/notebooks/; its steps reuse what earlier runs left (finished training runs, saved
# evaluation records), so a second `make figures` reruns nothing.
NB_DIR    := $(RUNS)/notebooks
NOTEBOOKS := 01_data 02_pretrain 03_models 04_dataset_size 05_durability 06_metrics 07_qualitative
PAPERMILL := $(PY) -m papermill -k python3 --execution-timeout 7200
NB_PARAMS  = -p scale $(SCALE) -p progress False $(if $(SEEDS),-y "seeds: [$(SEEDS)]")
# The notebooks run on every module but the benchmarks and the recipe sweep.
NB_SRC    := $(filter-out hmg/bench/% hmg/study/calibrate.py,$(wildcard hmg/*.py hmg/*/*.py))
$(NB_DIR)/%.ipynb: notebooks/%.ipynb params/$(SCALE).yaml $(NB_SRC) | $(ENV)
	@mkdir -p $(@D)
	$(PAPERMILL) $< $(@D)/.$*.tmp.ipynb $(NB_PARAMS) && mv $(@D)/.$*.tmp.ipynb $@ \
	    || { rm -f $(@D)/.$*.tmp.ipynb; exit 1; }
$(NB_DIR)/01_data.ipynb: $(RUNS)/data/.done
$(NB_DIR)/02_pretrain.ipynb: $(NB_DIR)/01_data.ipynb
$(NB_DIR)/03_models.ipynb: $(NB_DIR)/02_pretrain.ipynb
$(NB_DIR)/04_dataset_size.ipynb: $(NB_DIR)/03_models.ipynb
$(NB_DIR)/05_durability.ipynb: $(NB_DIR)/03_models.ipynb
$(NB_DIR)/06_metrics.ipynb: $(NB_DIR)/04_dataset_size.ipynb $(NB_DIR)/05_durability.ipynb
$(NB_DIR)/07_qualitative.ipynb: $(NB_DIR)/05_durability.ipynb

pretrain:    $(NB_DIR)/02_pretrain.ipynb
models:      $(NB_DIR)/03_models.ipynb
ablation:    $(NB_DIR)/04_dataset_size.ipynb
durability:  $(NB_DIR)/05_durability.ipynb
metrics:     $(NB_DIR)/06_metrics.ipynb
qualitative: $(NB_DIR)/07_qualitative.ipynb
figures:     $(foreach n,$(NOTEBOOKS),$(NB_DIR)/$(n).ipynb)

# Every locomotion family with the stepping expert it ships with, measured without writing a dataset
# (figures/locomotion_quality.*; a family that passes goes into params/<scale>.yaml, which lists what ships);
# beside it the force-aware expert on every family and the plain one on the side step
# (figures/locomotion_quality_<expert>.*).
locomotion: $(ENV)
	$(PY) -m hmg locomotion --scale $(SCALE)
	$(PY) -m hmg locomotion --scale $(SCALE) --expert force_aware
	$(PY) -m hmg locomotion --scale $(SCALE) --families side_step --expert plain

# The sweep that chose the scale's training recipe and its budget N (figures/calibration*.*; finished runs are reused).
calibrate: $(RUNS)/data/.done
	$(PY) -m hmg calibrate --scale $(SCALE)

# JupyterLab on the notebooks (the same kernel and package).
lab: $(ENV)
	$(PY) -m jupyter lab notebooks/ $(if $(filter 0,$(shell id -u)),--allow-root)

# Benchmarks (run alone on an idle machine): collection vs raw physics, cache vs HDF5 reading,
# training throughput, and batched motion completion with the scale's MoCapAct-Large model.
bench: $(NB_DIR)/03_models.ipynb
	$(PY) -m hmg bench --data $(RUNS)/data/large --policy $(RUNS)/models/scratch-large-s0

# Regenerate environment.lock from requirements.in (pip-tools in a throw-away environment).
lock:
	python3 -m venv /tmp/hmg-lock && /tmp/hmg-lock/bin/pip install --quiet pip-tools
	/tmp/hmg-lock/bin/pip-compile --strip-extras --allow-unsafe --no-header \
	    --output-file environment.lock requirements.in

# Executed notebooks and evaluation records (training runs and data stay); clean-data: the data too.
clean:
	rm -rf $(RUNS)/notebooks $(RUNS)/evaluation

clean-data:
	rm -rf $(RUNS)/clips $(RUNS)/data $(RUNS)/DATA_FINGERPRINT
