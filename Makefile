# Two commands do all the set-up: `make test` and `make demo`. Both create .venv when missing
# and (re)install the project when pyproject.toml or constraints.txt changed.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.gammapilot-installed
EXTRAS ?= all,dev

.PHONY: test lint demo install clean

$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[$(EXTRAS)]"
	@touch $@

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .

# pytest exits 5 when it collected nothing: that is a failure here, not a pass.
test: $(STAMP) lint
	@$(BIN)/python -m pytest; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: no tests were collected" >&2; exit 1; fi; exit $$rc

# The main job end to end at a small scale: demonstrations -> training (the memory policy:
# scan memory and a learned stop) -> one DAgger iteration -> ONNX -> service -> closed-loop
# rollouts -> metrics report. Each step's output is a file target, so a second `make demo`
# reuses what is already built and only serves and rolls out again.
DEMO := runs/demo
DEMO_DEMOS ?= 40
DEMO_EPOCHS ?= 12
DEMO_ENSEMBLE ?= 1
DEMO_EPISODES ?= 2
DEMO_DAGGER_EPISODES ?= 6
DEMO_PORT ?= 7447

$(DEMO)/scene_%.png: | $(STAMP)
	$(BIN)/gammapilot scene show --scene $* --out $@ > /dev/null

$(DEMO)/demos.h5: | $(STAMP)
	$(BIN)/gammapilot generate --n-demos $(DEMO_DEMOS) --workers 2 --out $@

$(DEMO)/train/eval/eval.json: $(DEMO)/demos.h5
	$(BIN)/gammapilot train $< --config memory --epochs $(DEMO_EPOCHS) \
	  --ensemble $(DEMO_ENSEMBLE) --out $(DEMO)/train \
	  $(if $(wildcard $(DEMO)/train/checkpoints/last.json),--resume)
	$(BIN)/gammapilot evaluate $(DEMO)/train

$(DEMO)/dagger/dagger.json: $(DEMO)/train/eval/eval.json
	$(BIN)/gammapilot dagger $(DEMO)/demos.h5 --init $(DEMO)/train --out $(DEMO)/dagger \
	  --iterations 1 --episodes $(DEMO_DAGGER_EPISODES) --val-episodes 4 --epochs 2

$(DEMO)/policy.onnx: $(DEMO)/dagger/dagger.json
	$(BIN)/gammapilot export $(DEMO)/dagger --out $@

demo: $(STAMP) $(foreach i,0 1 2 3 4,$(DEMO)/scene_$(i).png) $(DEMO)/policy.onnx
	@set -e; rm -rf $(DEMO)/report; serve=; metrics=; \
	trap 'kill -TERM $$metrics $$serve 2>/dev/null || true; wait $$serve 2>/dev/null || true' EXIT; \
	$(BIN)/gammapilot serve --model $(DEMO)/policy.onnx --listen tcp/127.0.0.1:$(DEMO_PORT) \
	  --metrics-port 0 --log-level warning & serve=$$!; \
	$(BIN)/gammapilot health --connect tcp/127.0.0.1:$(DEMO_PORT) --wait 60 --quiet; \
	$(BIN)/gammapilot metrics --connect tcp/127.0.0.1:$(DEMO_PORT) \
	  --expect $$(( 3 * $(DEMO_EPISODES) )) --timeout-s 600 --out-dir $(DEMO)/report \
	  > $(DEMO)/metrics.log 2> $(DEMO)/metrics.err & metrics=$$!; \
	$(BIN)/gammapilot rollout --episodes $(DEMO_EPISODES) --run demo \
	  --connect tcp/127.0.0.1:$(DEMO_PORT) --wait-metrics-s 30; \
	wait $$metrics || { cat $(DEMO)/metrics.err; exit 1; }; cat $(DEMO)/metrics.log; \
	echo "open-loop evaluation: $(DEMO)/train/eval/eval.md; DAgger: $(DEMO)/dagger/success.png;" \
	  "scenes: $(DEMO)/scene_*.png; demonstrations: $(DEMO)/demos.preview.png"

clean:
	rm -rf runs .pytest_cache .ruff_cache .hypothesis
