# Two entry points on a fresh clone: `make demo` (the main job) and `make test` (the test suite).
# Each creates .venv with everything it needs. TORCH is the torch requirement (one pip requirement, e.g.
# TORCH="torch>=2.11,<3"); TORCH_INDEX, when set, is the package index torch alone comes from, e.g.
# `make test TORCH=torch TORCH_INDEX=https://download.pytorch.org/whl/cpu`.
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
TORCH_INDEX ?=
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl

.PHONY: demo test test-no-bf16 lint bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "$(TORCH)" $(if $(TORCH_INDEX),--index-url "$(TORCH_INDEX)")
	$(BIN)/pip install --quiet -e ".[test,sweep]"
	touch $@

# First a shipped agent (models/agents/, trained at the paper's RL scale) plays 3 episodes: its return and
# demo_out/agent.gif in seconds. Then RAD on the shipped cartpole-swingup VPCPM encoder, frozen (features cached),
# 20k environment steps at a CPU scale (batch 128, hidden 256), evaluated every 5k steps, with progress on a
# terminal or in a log file; ends with demo_out/run/results.md + curves.png.
DEMO_AGENT ?= models/agents/cartpole-swingup-rad-vpcpm-frozen
demo: $(BIN)/.installed
	$(BIN)/sb3-vpcpm evaluate $(DEMO_AGENT) --episodes 3 --video demo_out/agent.gif
	$(BIN)/sb3-vpcpm train --task cartpole-swingup --algo rad --encoder models/cartpole-swingup --mode frozen \
		--env-steps 20000 --eval-freq 5000 --eval-episodes 5 --batch-size 128 --hidden 256 --seed 0 \
		--out demo_out/run --overwrite

test: $(BIN)/.installed
	$(BIN)/ruff check sb3_vpcpm tests benchmarks
	$(BIN)/python -m pytest -q -n 2 tests

# The tests whose numbers depend on the encoder's precision, with bf16 resolution forced off (what a CPU without
# native bf16 resolves "auto" to), so that a machine with bf16 cannot hide what fails without it.
PRECISION_TESTS ?= tests/test_shipped_agents.py tests/test_torch_layers.py tests/test_algorithms.py \
	tests/test_conv_cache.py tests/test_frozen_semantics.py tests/test_stock_sac.py tests/test_slim_agents.py
test-no-bf16: $(BIN)/.installed
	SB3_VPCPM_NATIVE_BF16=0 $(BIN)/python -m pytest -q -n 2 $(PRECISION_TESTS)

lint: $(BIN)/.installed
	$(BIN)/ruff check sb3_vpcpm tests benchmarks

# Every benchmark; each prints a Markdown table (docs/performance.md quotes them). Takes tens of minutes on 2 cores.
bench: $(BIN)/.installed
	for b in envs buffer encoder collect pretrain sac; do $(BIN)/python benchmarks/bench_$$b.py || exit 1; done

clean:
	rm -rf $(VENV) demo_out .pytest_cache
