# latentbench: `make demo` and `make test` are all a fresh clone needs.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# A GPU user overrides this, e.g. `make TORCH_SPEC="torch==2.13.0 --index-url ..." install`.
TORCH_SPEC ?= torch==2.13.0
EXTRAS ?= dev,dask

.PHONY: install demo test lint format type bench results publish-quick particles suite robustness clean

$(VENV)/bin/activate:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

$(VENV)/.installed: $(VENV)/bin/activate pyproject.toml
	@$(PY) -c "import torch" 2>/dev/null || $(PIP) install -q $(TORCH_SPEC)
	$(PIP) install -q -e ".[$(EXTRAS)]"
	@touch $@

install: $(VENV)/.installed

# The bare commands: data/quick.h5 (kept when it already holds this dataset), then every
# estimator into the untracked results/quick/ (never the published results/published/).
demo: install
	$(VENV)/bin/latentbench collect
	$(VENV)/bin/latentbench info data/quick.h5
	$(VENV)/bin/latentbench compare --methods all --jobs 2 --force

# two pytest-xdist workers, one torch thread and one BLAS thread each (tests/conftest.py): the two
# cores; 3:20-4:40 of pytest (5:46 with the install) on fresh clones on a quiet 2-core
# development machine on the evening of 2026-12-24; 8:29 that morning on the machine before its
# restart (9:58 before the BLAS limit and the trims of that day)
test: install
	$(VENV)/bin/pytest -n 2

lint: install
	$(VENV)/bin/ruff check src tests bench
	$(VENV)/bin/ruff format --check src tests bench

format: install
	$(VENV)/bin/ruff format src tests bench
	$(VENV)/bin/ruff check --fix src tests bench

type: install
	$(VENV)/bin/mypy src/latentbench

bench: install
	$(PY) bench/render.py
	$(PY) bench/filter.py
	$(PY) bench/compare_scale.py
	$(PY) bench/online.py
	$(VENV)/bin/latentbench collect
	$(PY) bench/train_throughput.py

# Only these two targets rewrite the published reference results (tracked in git).
results: install
	$(VENV)/bin/latentbench collect --preset standard --out data/standard.h5
	$(VENV)/bin/latentbench compare --data data/standard.h5 --preset standard --methods all \
		--seeds 0,1,2 --jobs 2 --out results/published/standard --resume

# every task at standard size (`latentbench suite`; resumable), untracked until it is published
suite: install
	$(VENV)/bin/latentbench suite --preset standard --seeds 0,1,2 --jobs 2 --out results/suite --resume

# the standard task with one appearance setting changed at a time (`latentbench robustness`;
# resumable), published: 5 control episodes per run, not the preset's 20 (the particle filters'
# 20 would add about 12 core-minutes a variant to a study of about 40)
robustness: install
	$(VENV)/bin/latentbench robustness --preset standard --seeds 0 --jobs 2 --control 5 \
		--out results/published/robustness --resume

publish-quick: install
	$(VENV)/bin/latentbench collect --preset quick --out data/quick.h5
	$(VENV)/bin/latentbench compare --data data/quick.h5 --preset quick --methods all --seeds 0 \
		--jobs 2 --out results/published/quick --force

# The particle sweep (issue 16): CNFPF trained on the standard preset, seed 0 (its staged NFPF
# first; --resume keeps finished checkpoints), then its learned proposal against the bootstrap
# and NFPF's codes proposal on the same model at 10-1000 particles, 5 filter seeds each.
particles: install
	$(VENV)/bin/latentbench collect --preset standard --out data/standard.h5
	$(VENV)/bin/latentbench train cnfpf --data data/standard.h5 --nfpf.ae-finetune-epochs 2 \
		--epochs 10 --out models/cnfpf-standard.pt --resume
	$(VENV)/bin/latentbench particles --checkpoint models/cnfpf-standard.pt --data data/standard.h5 \
		--preset standard --segments 40 --jobs 2 --out results/particles --force

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
