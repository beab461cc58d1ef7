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

DEMO := runs/demo
demo: $(STAMP)
	@mkdir -p $(DEMO)
	$(BIN)/gammapilot spec > $(DEMO)/spec.json
	$(BIN)/gammapilot wire example --out-dir $(DEMO)/wire
	$(BIN)/gammapilot wire check $(DEMO)/wire/request.safetensors

clean:
	rm -rf runs .pytest_cache .ruff_cache .hypothesis
