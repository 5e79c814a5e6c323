# Two set-up commands on a fresh clone: `make demo` and `make test`. Both bootstrap .venv first.
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test test-long study lint bench bootstrap

$(VENV)/.bootstrapped: requirements.lock pyproject.toml scripts/bootstrap.sh
	bash scripts/bootstrap.sh

bootstrap: $(VENV)/.bootstrapped

demo: bootstrap
	$(BIN)/snare-feat demo

# The ablation study, powered for the claims it tests (docs/study.md): an 800-object benchmark with its own
# stand-in encoder (the demo pipeline, into its own folder), 5 seeds, and only the rows that test a claim
# (MAGiC, - view context, - object context, MATCH; `--variants`/`--views` give the full table). 10 epochs: MAGiC's
# validation plateaus from epoch 6 at this size. One process with 2 threads, not --cluster local:2: two 1-thread
# workers took about 1.7x longer per pair of runs on this 2-core machine (measured 2026-12-22, docs/performance.md).
# Its stand-in is not held to the demo's 10 minutes: the ResNet of width 16 (the demo's width 12 at 2,000 steps read
# the exact count at 66.5 and taller at 87.3 on this benchmark: docs/study.md), and the demo's 4,000 warm-up steps
# since stand-in v10 (2,200 before), in fp32 as v10 was validated on this benchmark (the demo's default since
# 2026-12-24, the image tower in bf16 where the CPU has it with its attention pool for its first token, is another
# draw; this is v10 as validated).
STUDY_OUT := demo_out/study-800
STUDY_DATA := $(STUDY_OUT)/benchmark/folds
study: bootstrap
	$(BIN)/snare-feat demo --out $(STUDY_OUT) --objects 800 --model snare_features/configs/study-clip.json \
		--warmup-steps 4000 --precision fp32
	$(BIN)/snare-feat study --train $(STUDY_DATA)/train.json --val $(STUDY_DATA)/val.json \
		--test $(STUDY_DATA)/test_labelled.json --store $(STUDY_OUT)/features.zarr --seeds 0-4 \
		--epochs 10 --warmup-steps 100 --variants no-view-context,no-object-context,match --views "" \
		--out $(STUDY_OUT)/study

# The suite without the tests marked `long` (a warm-up that must learn, whose outcome varies with the CPU's floating
# point: docs/demo.md); `make test-long` runs those.
test: bootstrap
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n auto --dist loadgroup -m "not long"

test-long: bootstrap
	$(BIN)/python -m pytest -q -m long

bench: bootstrap
	$(BIN)/python benchmarks/extract.py
	$(BIN)/python benchmarks/train.py
