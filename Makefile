# reachjax: two commands on a fresh machine: `make multivehicle` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PRESET ?= quick
# SEED=N: the seed of every random stream (default: the preset's); REFIT_SEEDS=K: K refits of the same labels;
# DEVICES=N|all: run on the first N (or all) local devices
# PRESET=smoke|quick|paper|paper-eps (paper-eps: the paper's epsilon 1e-4 on a CPU, resumable after every step)
STUDY_ARGS = --preset $(PRESET) $(if $(SEED),--seed $(SEED) --out runs/$@$(if $(filter-out quick,$(PRESET)),_$(PRESET))_seed$(SEED)) \
	$(if $(REFIT_SEEDS),--refit-seeds $(REFIT_SEEDS)) $(if $(DEVICES),--devices $(DEVICES))

.PHONY: install test test-fast lint docs multivehicle rocket rocket-nogo dubins3d air3d dubins3d-wind bench gpu-run clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev,plots,groundtruth]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile tests

test-fast: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile -m "not slow" --enforce-fast-tier tests

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

# the documentation site into site/ (mkdocs.yml, strict: a broken link or reference fails)
DOCS_STAMP := $(VENV)/.docs-installed
$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e ".[docs]"
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(PY) -m mkdocs build --strict

multivehicle: $(STAMP)
	$(PY) -m experiments.multivehicle $(STUDY_ARGS)

rocket: $(STAMP)
	$(PY) -m experiments.rocket_landing $(STUDY_ARGS)

rocket-nogo: $(STAMP)
	$(PY) -m experiments.rocket_landing_nogo $(STUDY_ARGS)

dubins3d: $(STAMP)
	$(PY) -m experiments.dubins3d $(STUDY_ARGS)

# disturbed systems against their grid game (docs/air3d.md): PRESET=quick|smoke, SEED=N
AIR3D_ARGS = --preset $(PRESET) $(if $(SEED),--seed $(SEED) --out runs/$@$(if $(filter-out quick,$(PRESET)),_$(PRESET))_seed$(SEED))

air3d: $(STAMP)
	$(PY) -m experiments.air3d --system air3d $(AIR3D_ARGS)

dubins3d-wind: $(STAMP)
	$(PY) -m experiments.air3d --system dubins3d_wind $(AIR3D_ARGS)

bench: $(STAMP)
	$(PY) -m benchmarks.run_all

# One GPU run (benchmarks/gpu_run.py): no venv, the machine's own python with jax[cuda], torch, ...;
# GPU_RUN_TINY=1 for the tiny CPU run; OUT=DIR for the output folder
gpu-run:
	PYTHONPATH=. $(PYTHON) -m benchmarks.gpu_run

clean:
	rm -rf $(VENV) runs site .pytest_cache
