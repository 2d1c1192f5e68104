# Every target creates .venv when it is missing (or when the dependency files changed).
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
RUN_DIR ?= runs/pets-cartpole-$(shell date +%Y%m%d-%H%M%S)

.PHONY: run test lint bench bench-pets bench-pendulum clean

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e ".[dev]"
	@touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/mbrax train pets --task cartpole-swingup --seed 0 --out $(RUN_DIR)

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks
	$(VENV)/bin/ruff format --check src tests benchmarks

test: $(STAMP) lint
	$(VENV)/bin/pytest -n 2 --dist loadfile tests

bench: $(STAMP)
	$(PY) benchmarks/pets_cartpole.py
	$(PY) benchmarks/pets_pendulum_gym.py
	$(PY) benchmarks/calibration.py
	$(PY) benchmarks/ilqr_sysid.py
	$(PY) benchmarks/ilqr_cartpole.py --write

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
