# Set-up, tests and demos for ufl-smooth. Everything runs inside .venv.
PYTHON_CANDIDATES := python3.13 python3.12 $(wildcard $(HOME)/.pyenv/versions/3.1[2-9]*/bin/python3)
PY := $(firstword $(foreach p,$(PYTHON_CANDIDATES),$(shell command -v $(p) >/dev/null 2>&1 && \
	$(p) -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null && echo $(p))))
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup test test-serial test-mpi demo lint bench clean

$(BIN)/ufl-smooth: pyproject.toml
	@if [ -z "$(PY)" ]; then \
	  echo "error: ufl-smooth needs Python >= 3.12 (dolfinx-solver-real); none found on PATH or in ~/.pyenv" >&2; \
	  exit 1; fi
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $@

setup: $(BIN)/ufl-smooth

test: setup test-serial test-mpi

test-serial: setup
	$(BIN)/python -m pytest -q

test-mpi: setup
	$(BIN)/mpiexec -n 2 $(BIN)/python -m pytest -q -m 'mpi and not serial' -p no:cacheprovider

lint: setup
	$(BIN)/ruff check ufl_smooth forms tests demos benchmarks

demo: setup
	@for d in demos/demo_*.py; do echo "== $$d"; $(BIN)/python $$d || exit 1; done
	@echo "results are in out/"

bench: setup
	$(BIN)/python benchmarks/bench_quality.py --quick --json out/bench_quality_quick.json --summary out/bench_quality_quick.md
	$(BIN)/python benchmarks/bench_mixed.py --quick --json out/bench_mixed_quick.json
	$(BIN)/python benchmarks/bench_strategies.py --json out/bench_strategies.json
	$(BIN)/python benchmarks/bench_linear.py --json out/bench_linear.json
	$(BIN)/python benchmarks/bench_scaling.py --cells quadrilateral triangle --mpi --json out/bench_scaling.json --plot out/bench_scaling.png
	$(BIN)/python benchmarks/bench_scaling.py --cells engine --linear-solver lu krylov --json out/bench_engine.json
	$(BIN)/python benchmarks/bench_scaling.py --cells quadrilateral --max-n 448 --linear-solver lu --json out/bench_scaling_lu.json

clean:
	rm -rf $(VENV) out
