# Two commands do all the set-up: `make test` and `make demo`. Both create .venv when missing
# and (re)install the project when pyproject.toml or constraints.txt changed.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.gammapilot-installed
# `all` is every deployable part; viz (rerun-sdk, for `gammapilot view` and `metrics --rrd`) is
# added for development and its tests. Without PyPI at hand: make install EXTRAS=all,dev (the
# recording tests then skip).
EXTRAS ?= all,viz,dev

.PHONY: test lint demo paper install clean FORCE

$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[$(EXTRAS)]"
	@touch $@

install: $(STAMP)

# LeRobot's own venv (its torch and torchvision pins clash with ours), in which
# tests/test_lerobot_reader.py reads `gammapilot dataset export`'s folders with LeRobot itself
LEROBOT_VENV := .venv-lerobot
$(LEROBOT_VENV)/.installed: tests/lerobot/build-venv.sh tests/lerobot/constraints.txt
	bash tests/lerobot/build-venv.sh $(LEROBOT_VENV)

lint: $(STAMP)
	$(BIN)/ruff check .

# pytest exits 5 when it collected nothing: that is a failure here, not a pass.
test: $(STAMP) $(LEROBOT_VENV)/.installed lint
	@$(BIN)/python -m pytest; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: no tests were collected" >&2; exit 1; fi; exit $$rc

# The main job end to end at a small scale: demonstrations -> training (the memory policy:
# scan memory and a learned stop) -> one DAgger iteration -> ONNX -> service -> closed-loop
# rollouts -> metrics report. Each step's output is a file target, so a second `make demo`
# reuses what is already built and only serves and rolls out again. Each size is recorded in a
# stamp file ($(DEMO)/.size-<NAME>, rewritten only when the value changes), and each step
# depends on the stamps of the sizes it uses: a changed DEMO_* rebuilds what depends on it,
# and only that, and says so.
DEMO := runs/demo
DEMO_DEMOS ?= 40
DEMO_EPOCHS ?= 12
DEMO_ENSEMBLE ?= 1
DEMO_EPISODES ?= 2
DEMO_DAGGER_EPISODES ?= 6

# what each recorded size rebuilds when it changes
$(DEMO)/.size-DEMOS: BUILDS = $(DEMO)/demos.h5
$(DEMO)/.size-EPOCHS $(DEMO)/.size-ENSEMBLE: BUILDS = $(DEMO)/train
$(DEMO)/.size-DAGGER_EPISODES: BUILDS = $(DEMO)/dagger
$(DEMO)/.size-%: FORCE
	@mkdir -p $(@D); new='$(DEMO_$*)'; old="$$(cat $@ 2>/dev/null)"; \
	if [ "$$old" != "$$new" ]; then echo "$$new" > $@; \
	  if [ -e $(BUILDS) ]; then \
	    echo "make demo: DEMO_$*=$$new (built with $${old:-an unrecorded value}): rebuilding" \
	      "$(BUILDS) and what follows from it"; fi; \
	fi

FORCE:
.PRECIOUS: $(DEMO)/.size-%

# the built steps, and a file touched as `make demo` starts: a step newer than it was rebuilt
DEMO_STEPS = $(DEMO)/demos.h5 $(DEMO)/train/eval/eval.json $(DEMO)/dagger/dagger.json \
	$(DEMO)/policy.onnx
ifneq ($(filter demo,$(MAKECMDGOALS)),)
DEMO_START := $(shell mkdir -p $(DEMO) && touch $(DEMO)/.make-start && echo $(DEMO)/.make-start)
endif

$(DEMO)/scene_%.png: | $(STAMP)
	$(BIN)/gammapilot scene show --scene $* --out $@ > /dev/null

$(DEMO)/demos.h5: $(DEMO)/.size-DEMOS | $(STAMP)
	$(BIN)/gammapilot generate --n-demos $(DEMO_DEMOS) --workers 2 --out $@

# $(call fresh,DIR): keep DIR when it was started after every prerequisite last changed (an
# unfinished run of these inputs, which its command resumes), else empty it: a run of other
# inputs is not continued (train --resume would refuse another dataset or config anyway).
fresh = d=$(1); keep=; if [ -f $$d/.started ]; then keep=1; \
	  for p in $^; do if [ $$p -nt $$d/.started ]; then keep=; fi; done; fi; \
	if [ -n "$$keep" ]; then echo "make demo: resuming the unfinished run in $$d"; \
	else rm -rf $$d; mkdir -p $$d; touch $$d/.started; fi

$(DEMO)/train/eval/eval.json: $(DEMO)/demos.h5 $(DEMO)/.size-EPOCHS $(DEMO)/.size-ENSEMBLE
	@$(call fresh,$(DEMO)/train)
	$(BIN)/gammapilot train $< --config memory --epochs $(DEMO_EPOCHS) \
	  --ensemble $(DEMO_ENSEMBLE) --out $(DEMO)/train \
	  $$(test -f $(DEMO)/train/checkpoints/last.json && echo --resume)
	$(BIN)/gammapilot evaluate $(DEMO)/train

$(DEMO)/dagger/dagger.json: $(DEMO)/train/eval/eval.json $(DEMO)/.size-DAGGER_EPISODES
	@$(call fresh,$(DEMO)/dagger)
	$(BIN)/gammapilot dagger $(DEMO)/demos.h5 --init $(DEMO)/train --out $(DEMO)/dagger \
	  --iterations 1 --episodes $(DEMO_DAGGER_EPISODES) --val-episodes 4 --epochs 2

$(DEMO)/policy.onnx: $(DEMO)/dagger/dagger.json
	$(BIN)/gammapilot export $(DEMO)/dagger --out $@

# The shipped policy (models/scan-v1.onnx, configs/scan.toml) is rolled out beside the one the
# demo trains, on the same episodes: the table shows a policy that finishes its scans.
demo: $(STAMP) $(foreach i,0 1 2 3 4,$(DEMO)/scene_$(i).png) $(DEMO)/policy.onnx
	@rebuilt=; reused=; for f in $(DEMO_STEPS); do \
	  if [ $$f -nt $(DEMO_START) ]; then rebuilt="$$rebuilt $$f"; else reused="$$reused $$f"; fi; \
	done; echo "make demo: rebuilt:$${rebuilt:- nothing}; reused:$${reused:- nothing}"
	@rm -rf $(DEMO)/report
	$(BIN)/gammapilot closed-loop --episodes $(DEMO_EPISODES) --video --out $(DEMO)/report \
	  --model demo=$(DEMO)/policy.onnx --shipped
	@echo "open-loop evaluation: $(DEMO)/train/eval/eval.md; DAgger: $(DEMO)/dagger/success.png;" \
	  "scenes: $(DEMO)/scene_*.png; demonstrations: $(DEMO)/demos.preview.png;" \
	  "episodes: $(DEMO)/report/<policy>/report/"

# The shipped policy from nothing: the pipeline with its recipe (runs/scan/model.onnx, its
# report and card). `--ship models/scan-v1.onnx` would replace the shipped one.
paper: $(STAMP)
	$(BIN)/gammapilot pipeline configs/scan.toml --out runs/scan

clean:
	rm -rf runs .pytest_cache .ruff_cache .hypothesis
