# Two entry points on a fresh clone: `make demo` (the main job) and `make test` (the test suite).
# Each creates .venv with everything it needs. Override TORCH to pick another torch build,
# e.g. `make test TORCH="torch --index-url https://download.pytorch.org/whl/cpu"`.
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl

.PHONY: demo test lint bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "$(TORCH)"
	$(BIN)/pip install --quiet -e ".[test]"
	touch $@

demo: $(BIN)/.installed
	$(BIN)/sb3-vpcpm demo --task cartpole-swingup --steps 250 --out demo_out/frames.png

test: $(BIN)/.installed
	$(BIN)/ruff check sb3_vpcpm tests benchmarks
	$(BIN)/python -m pytest -q -n 2 -m "not slow" tests

lint: $(BIN)/.installed
	$(BIN)/ruff check sb3_vpcpm tests benchmarks

bench: $(BIN)/.installed
	$(BIN)/python benchmarks/bench_envs.py

clean:
	rm -rf $(VENV) demo_out .pytest_cache
