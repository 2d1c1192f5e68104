# Every target creates .venv when it is missing (or when the dependency files changed).
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
RUN_DIR ?= runs/pets-cartpole-$(shell date +%Y%m%d-%H%M%S)

.PHONY: run test test-learning lint bench bench-peers peers clean pythons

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

# The tests, then those marked `numerics` on code generated for AVX only (no AVX2, FMA or
# AVX-512): what they assert must hold on any x86-64 CPU, not only on this one. The numerics
# tests run in that pass only (at full optimisation, the code users run, on the narrowest ISA);
# running them in the first pass too, unoptimised on this CPU's ISA, cost about 40 s of CPU. The first pass
# compiles with XLA's backend optimisation off and with its legacy loop emitters instead of the
# fusion emitters (TEST_XLA_FLAGS): most of the suite's time is compilation, which the first cuts
# by a fifth to a quarter and the two together by about two fifths (the emitter flag alone saves
# nothing); the numerics pass keeps XLA's defaults, so the solvers are also tested on the code
# users run. These flags miscompile the safety QP vmapped inside a scan, so the tests that run
# the QP (marker `qp`, QP in tests/conftest.py) have a pass of their own at optimisation level 0
# with the fusion emitters (QP_XLA_FLAGS). (Skipping LLVM's expensive
# passes as well, --xla_llvm_disable_expensive_passes, saved nothing on the whole pass: most
# tests took the same CPU, and a float64 QP test 16.6 s against 9.4 s.)
# The two workers run single-threaded (XLA's Eigen and scipy's OpenBLAS): two threads per worker
# on two cores only wait for each other. Long learning runs (marker `learning`, listed in
# tests/conftest.py) are left out; `make test-learning` runs them.
NUMERICS_ISA ?= AVX
# the files that hold the tests marked numerics (NUMERICS in tests/conftest.py): collecting only
# them keeps the second pass from importing every test module
NUMERICS_FILES := tests/safety/test_cbf.py tests/planners/test_lqr.py tests/planners/test_ilqr.py \
	tests/test_optim.py tests/test_numerics_isa.py
TEST_XLA_FLAGS ?= --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false \
	--xla_cpu_multi_thread_eigen=false
QP_XLA_FLAGS ?= --xla_backend_optimization_level=0 --xla_cpu_multi_thread_eigen=false
# the files that hold the tests marked qp (QP in tests/conftest.py)
QP_FILES := tests/safety tests/estimation/test_belief_safety.py tests/algos/test_pets.py \
	tests/models/test_calibration.py tests/test_cli.py
TEST_ENV := OPENBLAS_NUM_THREADS=1
test: $(STAMP) lint
	$(TEST_ENV) XLA_FLAGS="$$XLA_FLAGS $(TEST_XLA_FLAGS)" $(VENV)/bin/pytest -n 2 --dist loadfile --durations=15 -m "not learning and not numerics and not qp" tests
	$(TEST_ENV) XLA_FLAGS="$$XLA_FLAGS $(QP_XLA_FLAGS)" $(VENV)/bin/pytest -n 2 --dist loadfile -m "qp and not learning and not numerics" $(QP_FILES)
	XLA_FLAGS="$$XLA_FLAGS --xla_cpu_max_isa=$(NUMERICS_ISA)" $(VENV)/bin/pytest -n 2 --dist loadfile -m numerics $(NUMERICS_FILES)

test-learning: $(STAMP)
	$(TEST_ENV) XLA_FLAGS="$$XLA_FLAGS $(TEST_XLA_FLAGS)" $(VENV)/bin/pytest -n 2 --dist loadfile -m learning tests

# requires-python admits 3.11 to 3.14: every pinned dependency has a wheel for each, which this
# resolves from the package index without installing (the tests run on the Python at hand).
# pip evaluates environment markers on the Python running it, not on --python-version, so each
# version's dependencies are those whose marker holds on it (dm_control: below 3.13).
PYTHONS ?= 3.11 3.12 3.13 3.14
pythons: $(STAMP)
	@for v in $(PYTHONS); do \
	  deps=$$($(PY) -c "import sys, tomllib; from packaging.requirements import Requirement; \
	    d = tomllib.load(open('pyproject.toml', 'rb')); v = sys.argv[1]; \
	    env = {'python_version': v, 'python_full_version': v + '.0'}; \
	    rs = [Requirement(x) for x in d['project']['dependencies'] + \
	          d['project']['optional-dependencies']['dev']]; \
	    print(' '.join(repr(str(r).split(';')[0]) for r in rs \
	                   if r.marker is None or r.marker.evaluate(env)))" $$v); \
	  eval $(PY) -m pip install --dry-run --quiet --ignore-installed --target .pythons-$$v \
	    --python-version $$v --only-binary=:all: -c constraints.txt $$deps >/dev/null \
	    && echo "Python $$v: every dependency resolves to a wheel" \
	    || { echo "Python $$v: the dependencies do not resolve"; exit 1; }; \
	done

# mbrax's own benchmarks (hours on 2 cores); each writes its section of BENCHMARKS.md and
# benchmarks/results/<name>.json.
bench: $(STAMP)
	$(PY) benchmarks/pets_cartpole.py
	$(PY) benchmarks/pets_pendulum_gym.py
	$(PY) benchmarks/calibration.py
	$(PY) benchmarks/ilqr_sysid.py
	$(PY) benchmarks/ilqr_cartpole.py --write
	$(PY) benchmarks/dagger_sysid.py
	$(PY) benchmarks/safety.py --write
	$(PY) benchmarks/pilco_cartpole.py
	$(PY) benchmarks/roofline.py --write
	$(PY) benchmarks/compile_memory.py --write
	$(PY) benchmarks/mppi_rally.py --write
	$(PY) benchmarks/exploration.py --write

# The peers (mbrl-lib, pytorch_mppi) live in a venv of their own, never in mbrax's. PyTorch's
# CPU build comes from its own index; mbrl-lib 0.2.0 is installed without its pins.
PEERS := .venv-peers
PEERS_STAMP := $(PEERS)/.installed
TORCH_CPU_INDEX ?= https://download.pytorch.org/whl/cpu

$(PEERS_STAMP): benchmarks/peers/requirements.txt
	@test -x $(PEERS)/bin/python || $(PYTHON) -m venv $(PEERS) || python3 -m venv $(PEERS)
	$(PEERS)/bin/pip install --quiet --upgrade pip
	$(PEERS)/bin/pip install --quiet torch==2.13.0 --index-url $(TORCH_CPU_INDEX) \
		|| $(PEERS)/bin/pip install --quiet torch==2.13.0+cpu || $(PEERS)/bin/pip install --quiet torch==2.13.0
	$(PEERS)/bin/pip install --quiet -r benchmarks/peers/requirements.txt
	$(PEERS)/bin/pip install --quiet --no-deps mbrl==0.2.0
	@touch $(PEERS_STAMP)

peers: $(PEERS_STAMP)

# The same with the peers side by side: mbrl-lib's planning latency and PETS, pytorch_mppi on
# the rally task, and the end-to-end summary (reads what pets_cartpole.py and mbrl-lib's PETS
# saved; the latter runs within MBRL_PETS_BUDGET_MIN minutes and saves its progress as it goes).
MBRL_PETS_BUDGET_MIN ?= 120
bench-peers: $(STAMP) $(PEERS_STAMP)
	$(PY) benchmarks/planning_vs_mbrl.py --write
	$(PY) benchmarks/mppi_vs_pytorch.py --write
	@test -f benchmarks/out/pets_seed0.json || $(PY) benchmarks/pets_cartpole.py
	$(PEERS)/bin/python benchmarks/peers/mbrl_lib_pets.py --budget-min $(MBRL_PETS_BUDGET_MIN)
	$(PY) benchmarks/end_to_end.py --write

clean:
	rm -rf $(VENV) $(PEERS) .pytest_cache .ruff_cache

# The speed benchmarks on a GPU (benchmarks/gpu_speed.py: MPPI, PETS-size planning, SAC and
# world-model updates; compile times; sized for about 8 minutes, untimed on a GPU so far; no training runs). Where nvidia-smi
# sees a GPU, JAX's CUDA wheels (the `cuda` extra) go into the venv first, unless they are there,
# and the script writes its sections of BENCHMARKS.md, named by the device; elsewhere it refuses
# in one line (status 2).
.PHONY: bench-gpu
bench-gpu: $(STAMP)
	@if nvidia-smi -L >/dev/null 2>&1 && ! $(PY) -m pip show -q jax-cuda12-plugin 2>/dev/null; then \
	  $(PY) -m pip install --quiet -c constraints.txt -e ".[dev,cuda]" || exit 1; \
	fi
	$(PY) benchmarks/gpu_speed.py --write
