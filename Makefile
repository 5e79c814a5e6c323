# Two set-up commands on a fresh clone: `make demo` and `make test`. Both bootstrap .venv first.
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench bootstrap

$(VENV)/.bootstrapped: requirements.lock pyproject.toml scripts/bootstrap.sh
	bash scripts/bootstrap.sh

bootstrap: $(VENV)/.bootstrapped

demo: bootstrap
	$(BIN)/snare-feat demo

test: bootstrap
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

bench: bootstrap
	$(BIN)/python benchmarks/extract.py
	$(BIN)/python benchmarks/train.py
