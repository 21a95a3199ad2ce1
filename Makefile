# tz3d: every target creates .venv and installs the package when needed.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.tz3d-installed
PETSC  := $(VENV)/.tz3d-petsc
OUT    ?= out
# the test files spread over this many processes (pytest-xdist, one file per process at a time:
# its module fixtures are built once); most tests are single-threaded Python, and the solvers'
# thread pools are held to one thread each so that two processes do not spin on each other's cores
TEST_WORKERS ?= 2
TEST_ENV := OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1

.PHONY: demo test test-slow bench bench-stem lint clean petsc

$(STAMP): pyproject.toml scripts/system-deps.sh scripts/apt-missing.sh
	bash scripts/system-deps.sh
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev,fe3d]"
	$(BIN)/python -c "import tz3d.simulate as s; s.compile_kernels()"  # the 2D step kernel, compiled once (cached)
	touch $(STAMP)

# PETSc (Debian's) and petsc4py built for the venv: the 3D model under MPI (solid3d.linear_solver = "petsc")
$(PETSC): $(STAMP) scripts/petsc.sh scripts/apt-missing.sh
	bash scripts/petsc.sh $(BIN)/python
	touch $(PETSC)

petsc: $(PETSC)

# the main job: the 2D and the 3D model side by side (examples/benchmark_2d_vs_3d.py = tz3d bench)
demo: $(STAMP)
	$(BIN)/tz3d bench --out $(OUT) --dt 0.004

test: $(STAMP) $(PETSC)
	$(TEST_ENV) $(BIN)/python -m pytest -m "not slow" -q -n $(TEST_WORKERS) --dist loadfile

test-slow: $(STAMP) $(PETSC)
	$(TEST_ENV) $(BIN)/python -m pytest -m slow -q -n $(TEST_WORKERS) --dist loadfile

bench: $(STAMP) $(PETSC)
	$(BIN)/python benchmarks/run.py

# tz3d against STEM (Kratos GeoMechanics), an independent 3D code, in a venv of its own: STEM is a
# benchmark's tool, never a tz3d dependency (benchmarks/stem/compare_stem.py; docs/model3d.md)
STEM_VENV := .venv-stem
$(STEM_VENV)/.stem-installed: benchmarks/stem/requirements.txt
	test -x $(STEM_VENV)/bin/python || $(PYTHON) -m venv $(STEM_VENV)
	$(STEM_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(STEM_VENV)/bin/python -m pip install --quiet -r benchmarks/stem/requirements.txt
	touch $@

bench-stem: $(STAMP) $(STEM_VENV)/.stem-installed
	TZ3D_STEM_PYTHON=$(STEM_VENV)/bin/python $(BIN)/python benchmarks/stem/compare_stem.py --out $(OUT)/stem

lint: $(STAMP)
	$(BIN)/ruff check src tests examples benchmarks

clean:
	rm -rf $(OUT) .pytest_cache
