# One-command set-up: `make demo` and `make test` work on a fresh machine with only python3.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# Two stamps: `make demo` needs only the package (a plain install); the test tools and the
# optional extras the tests exercise come with `make test` (and lint, bench) on top of it.
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: demo test test-slow lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	@# an editable install leaves the package's bytecode to the first import, which cannot
	@# write it where PYTHONDONTWRITEBYTECODE is set: compiled here, each run starts about 0.1 s
	@# sooner (a plain `pip install` compiles it the same way)
	$(BIN)/python -m compileall -q src/isotrack
	touch $(STAMP)

$(TEST_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(TEST_STAMP)

demo: $(STAMP)
	$(BIN)/isotrack demo --out demo-out

test: $(TEST_STAMP)
	$(BIN)/lint-imports --no-cache
	$(BIN)/python -m pytest -m "not slow" -q

test-slow: $(TEST_STAMP)
	$(BIN)/python -m pytest -m slow -q

lint: $(TEST_STAMP)
	$(BIN)/ruff check src tests

bench: $(TEST_STAMP)
	$(BIN)/isotrack bench --quick

clean:
	rm -rf $(VENV) demo-out
