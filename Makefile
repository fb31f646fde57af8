# Two entry points for a fresh machine: `make demo` (the main job on a small built-in
# default) and `make test` (the whole test suite). Each creates .venv on first use.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
DEMO_DIR ?= runs/demo

.PHONY: install demo demo-toy test lint bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/pip install --quiet -e ".[dev]"
	touch $@

install: $(BIN)/.installed

demo: $(BIN)/.installed
	rm -rf $(DEMO_DIR)
	$(BIN)/vep demo --run-dir $(DEMO_DIR)

# the same stages on the toy task, in under a minute
demo-toy: $(BIN)/.installed
	rm -rf $(DEMO_DIR)_toy
	$(BIN)/vep toy $(DEMO_DIR)_toy/toy --tasks 2 --episodes 40 --seed 0
	$(BIN)/vep values $(DEMO_DIR)_toy/toy --gamma 0.95
	$(BIN)/vep inspect $(DEMO_DIR)_toy/toy --json $(DEMO_DIR)_toy/toy_summary.json
	$(BIN)/vep pretrain dataset=$(DEMO_DIR)_toy/toy method=vep steps=200 checkpoint_every=100 \
		run_dir=$(DEMO_DIR)_toy/pretrain_vep
	$(BIN)/vep train env=toy:2 encoder=$(DEMO_DIR)_toy/pretrain_vep/encoder ppo.total_frames=4096 \
		eval_episodes=5 run_dir=$(DEMO_DIR)_toy/ppo_toy

# the layered imports (pyproject.toml, [tool.importlinter]), the docs site with --strict,
# then the whole test suite on two workers; the tests that start a local Ray cluster run on
# one of them, one at a time (their xdist_group), the rest use tmp_path folders of their own
test: $(BIN)/.installed
	$(BIN)/lint-imports --no-cache
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup

lint: $(BIN)/.installed
	$(BIN)/ruff check .

bench: $(BIN)/.installed
	$(BIN)/python benchmarks/bench_values.py
	$(BIN)/python benchmarks/bench_sampler.py --json benchmarks/results_bench_sampler.json
	$(BIN)/python benchmarks/bench_pretrain.py --json benchmarks/results_bench_pretrain.json
	$(BIN)/python benchmarks/bench_ppo.py --json benchmarks/results_bench_ppo.json
	$(BIN)/python benchmarks/bench_street_nav.py --json benchmarks/results_bench_street_nav.json
	$(BIN)/pip install --quiet -e ".[ray]"  # the job graph's benchmark times the Ray executor
	$(BIN)/python benchmarks/bench_experiment.py --json benchmarks/results_bench_experiment.json

clean:
	rm -rf $(VENV) runs .pytest_cache

# the documentation site (mkdocs.yml): `make docs` builds it into site/ and fails on any
# warning (a broken link or anchor, a missing page, an unresolved API reference);
# `make docs-serve` serves it with live reload at http://127.0.0.1:8000 (NO_MKDOCS_2_WARNING
# silences mkdocs-material's end-of-life banner, which is not a build warning)
.PHONY: docs docs-serve

docs: $(BIN)/.installed
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

docs-serve: $(BIN)/.installed
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs serve
