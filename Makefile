# Two entry points: `make demo` (set up, then run the main job on the embedded
# default) and `make test`. Either may come first on a fresh machine.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.clap-installed

.PHONY: demo paper test test-fast test-faults bench clean

# Bytecode is written once, under the venv, and read by every later process: where PYTHONDONTWRITEBYTECODE is set
# each interpreter would compile torch, transformers and prefect again (8 s against 12-16 s for their imports, on
# two cores), and the tests start dozens (workers, servers, subprocesses).
export PYTHONDONTWRITEBYTECODE :=
export PYTHONPYCACHEPREFIX := $(CURDIR)/$(VENV)/pycache

TEST_STAMP := $(VENV)/.clap-test-installed

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first, pinned: this wheel is the CPU build that lies on the machine;
	# an unpinned torch would pull a multi-GB CUDA build.
	# --no-compile: a module is byte-compiled when it is first imported, not all of transformers' and sympy's at install
	$(PY) -m pip install --quiet --no-compile torch==2.13.0
	$(PY) -m pip install --quiet --no-compile -e .
	touch $(STAMP)

# what only the tests need (pytest, prefect-dask for the Dask cluster, moto's S3 server): not the demo's to wait for
$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install --quiet --no-compile -e '.[test]'
	touch $(TEST_STAMP)

# A newcomer's first run, minutes on two cores: the intro world (three long-tail roadblocks) and 20 + 40 prompt
# epochs in place of the paper's 50 + 100; every stage and the methods that answer the paper's question
demo: $(STAMP)
	PREFECT_HOME=$(CURDIR)/.prefect $(VENV)/bin/clap demo --preset intro --stage1-epochs 20 --stage2-epochs 40 \
		--workdir demo_data

# The paper's table: the demo world (six long-tail roadblocks), the paper's budgets, every baseline and ablation
# (hours on two cores; not timed here)
paper: $(STAMP)
	PREFECT_HOME=$(CURDIR)/.prefect $(VENV)/bin/clap demo --preset demo --methods all --seeds 3 --workdir paper_data

# Two worker processes (pytest-xdist), each test file on one of them (its module fixtures are built once), torch at
# one thread in each: two workers of two threads on two cores lose more to contention than they gain.
WORKERS ?= 2
PARALLEL := OMP_NUM_THREADS=1 $(PY) -m pytest -n $(WORKERS)

# Every test but the long fault runs, the slow ones (flows through Prefect, demo runs) included; CI runs this.
# Files go to the workers in collection order, the heaviest first (tests/conftest.py, HEAVY_FIRST), not xdist's
# default of the most tests first, which left the long flow files for last and one worker idle at the end.
# pytest exits 5 when it collected nothing: say so, and fail. The slowest 25 are listed: where the time goes.
test: $(TEST_STAMP)
	@env -u CLAP_FUZZ_EXAMPLES $(PARALLEL) --dist loadfile --no-loadscope-reorder -q -m "not faults" --durations=25; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; fi; exit $$rc

# The long fault runs (SIGKILLs at commit points, two refreshes at once, a full disk, clusters sharing nothing):
# docs/operations.md, "Faults: what survives what". The full kill sweep is `python -m benchmarks.faults`.
test-faults: $(TEST_STAMP)
	@$(PY) -m pytest -q -m faults --durations=0; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test-faults: pytest collected no tests" >&2; fi; exit $$rc

# The edit loop: everything but the tests marked slow, each fuzz property on 50 cases (make test: 200); a worker
# takes the next test as it frees up, the files here having no costly module fixtures.
test-fast: $(TEST_STAMP)
	@CLAP_FUZZ_EXAMPLES=50 $(PARALLEL) --dist worksteal -q -m "not slow and not faults"; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test-fast: pytest collected no tests" >&2; fi; exit $$rc

bench: $(STAMP)
	$(PY) -m benchmarks.ingest

# the Prefect server the demo's commands shared (orchestration/server.py) is stopped before its home goes
clean:
	-@[ -x $(VENV)/bin/clap ] && PREFECT_HOME=$(CURDIR)/.prefect $(VENV)/bin/clap server stop
	rm -rf demo_data paper_data .prefect .pytest_cache
