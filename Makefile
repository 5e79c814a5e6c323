# Two set-up commands on a fresh clone: `make demo` and `make test`. Both bootstrap .venv first.
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test study lint bench bootstrap

$(VENV)/.bootstrapped: requirements.lock pyproject.toml scripts/bootstrap.sh
	bash scripts/bootstrap.sh

bootstrap: $(VENV)/.bootstrapped

demo: bootstrap
	$(BIN)/snare-feat demo

# The ablation study on the demo's benchmark and store (built, or reused, by `snare-feat demo` first).
STUDY_DATA := demo_out/benchmark/folds
study: bootstrap
	$(BIN)/snare-feat demo --out demo_out
	$(BIN)/snare-feat study --train $(STUDY_DATA)/train.json --val $(STUDY_DATA)/val.json \
		--test $(STUDY_DATA)/test_labelled.json --store demo_out/features.zarr --seeds 0-4 \
		--epochs 20 --warmup-steps 100 --cluster local:2 --out demo_out/study

test: bootstrap
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n auto

bench: bootstrap
	$(BIN)/python benchmarks/extract.py
	$(BIN)/python benchmarks/train.py
