# opal_jax — every target creates .venv and installs into it when missing, so a fresh
# machine needs only Python 3.12 (found on PATH or under pyenv).
PY312 ?= $(shell for p in python3.12 python3 $(HOME)/.pyenv/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1 && { command -v $$p; break; }; done)
VENV  := .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.installed
RUN   := $(PY) -m opal_jax

# Overridable knobs (see README): ENV, METHOD, SEEDS, DATASET, N, SEED, ARGS, N_DEMOS, REWARD,
# DEVICES (pretrain and offline only), TEST_WORKERS
ENV     ?= pointmaze-umaze-diverse
METHOD  ?= cql_opal
SEEDS   ?= 0
N       ?=
SEED    ?= 0
DATASET ?= data/$(ENV).hdf5
ARGS    ?=
N_DEMOS ?= 10
REWARD  ?= sparse
DEVICES ?= 1
# pytest-xdist workers for `make test`: the tests are mostly single-threaded XLA compiles, so two
# workers on CI's 2 cores take ~0.7x the wall-clock of one (614 s against 888 s, 2026-12-16)
TEST_WORKERS ?= 2
# the suite compiles far more than it runs: XLA:CPU's LLVM at -O1 (not the default -O2) took
# tests/experiments/test_online.py::test_tiny_cli_run alone from 127 s to 104 s, and the whole
# suite on 2 cores from 1007 s to 776 s (2026-12-20; that run's subprocess tests already had the
# cheaper reset of e3c0196). -O0 takes it from 884-942 s to 693 s (2026-12-25, this 2-core CPU,
# 1 330 s of test time against 1 836 s). Until then -O0 failed four SAC tests with NaN: the
# gradient of jnp.min over the twin critics divides by the count of members equal to the min, and
# in the fused -O0 program none compared equal (0/0). nets.critics.ensemble_min has no division.
# Training runs keep -O2.
TEST_XLA_FLAGS ?= --xla_cpu_multi_thread_eigen=false --xla_backend_optimization_level=0

.PHONY: help install demo test lint data expert pretrain offline table curves imitation online bench clean clean-runs

help:
	@echo "make demo      full CPU pipeline on the built-in default (pointmaze umaze)"
	@echo "make test      the test suite (CPU)"
	@echo "make data ENV=pointmaze-medium-diverse N=100000"
	@echo "make pretrain DATASET=data/x.hdf5 ARGS='--num-updates 2000'"
	@echo "make offline ENV=... METHOD=cql_opal|cql|iql|bc|cql_opal_c1 SEEDS=0,1,2,3"
	@echo "make curves ARGS='results/<env>/a.json results/<env>/b.json --out cmp.png'"
	@echo "make table | make imitation | make online | make expert | make bench | make lint"
	@echo "make install (the .venv every target creates when missing)"
	@echo "make clean     .venv and caches (keeps runs/: checkpoints, logs) | make clean-runs  deletes runs/"

$(STAMP): pyproject.toml
	@test -n "$(PY312)" || { echo "error: Python 3.12 not found (set PY312=/path/to/python3.12)"; exit 1; }
	@test -x $(PY) || $(PY312) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(RUN) demo $(ARGS)

test: $(STAMP)
	XLA_FLAGS="$(TEST_XLA_FLAGS) $(XLA_FLAGS)" $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests $(ARGS)

lint: $(STAMP)
	$(PY) -m ruff check opal_jax tests experiments benchmarks

data: $(STAMP)
	$(RUN) data generate --env $(ENV) --seed $(SEED) $(if $(N),--num-transitions $(N)) $(ARGS)

expert: $(STAMP)
	$(RUN) expert $(ARGS)

pretrain: $(STAMP)
	$(RUN) pretrain --dataset $(DATASET) --seeds $(SEEDS) --devices $(DEVICES) $(ARGS)

offline: $(STAMP)
	$(RUN) offline --env $(ENV) --method $(METHOD) --seeds $(SEEDS) --devices $(DEVICES) $(ARGS)

table: $(STAMP)
	$(RUN) table $(ARGS)

curves: $(STAMP)
	$(RUN) curves $(ARGS)

imitation: $(STAMP)
	$(RUN) imitation --env $(ENV) --num-demos $(N_DEMOS) --seeds $(SEEDS) $(if $(N),--num-transitions $(N)) $(ARGS)

online: $(STAMP)
	$(RUN) online --env $(ENV) --reward $(REWARD) --seeds $(SEEDS) $(if $(N),--num-transitions $(N)) $(ARGS)

bench: $(STAMP)
	$(RUN) bench $(ARGS)

# clean keeps runs/ (training checkpoints and logs, hours of work); clean-runs deletes it
clean:
	rm -rf $(VENV) .pytest_cache

clean-runs:
	rm -rf runs
