# hmg: every expensive step is a file target, so nothing reruns needlessly.
#   make            environment + the embedded default study's data
#   make test       the test suite
#   make data SCALE=smoke|default|paper [MOCAPACT=DIR]
SCALE    ?= default
PY       := .venv/bin/python
RUNS     := runs/$(SCALE)
ENV      := .venv/.installed
SOURCES  := $(wildcard hmg/*.py)
export MUJOCO_GL ?= egl

.PHONY: all env test data bench lock clean-data
.DELETE_ON_ERROR:

all: data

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
$(RUNS)/data/.done: $(ENV) params/$(SCALE).yaml $(SOURCES)
	$(PY) -m hmg.collect $(SCALE) $(if $(MOCAPACT),--mocapact-dir $(MOCAPACT))
	touch $@

# Benchmarks (run alone on an idle machine): collection vs raw physics, cache vs HDF5 reading.
bench: $(ENV)
	$(MAKE) data SCALE=smoke
	$(PY) -m hmg.bench --data runs/smoke/data/large

# Regenerate environment.lock from requirements.in (pip-tools in a throw-away environment).
lock:
	python3 -m venv /tmp/hmg-lock && /tmp/hmg-lock/bin/pip install --quiet pip-tools
	/tmp/hmg-lock/bin/pip-compile --strip-extras --allow-unsafe --no-header \
	    --output-file environment.lock requirements.in

clean-data:
	rm -rf $(RUNS)/clips $(RUNS)/data $(RUNS)/DATA_FINGERPRINT
