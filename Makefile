# The two commands a newcomer needs:  `make demo` (the whole pipeline on the built-in house) and `make test`.
# Every stage is a file target, so re-running skips the stages whose outputs are up to date.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo test install lint clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip >/dev/null
	$(BIN)/pip install -e '.[service,emulator,training,dev]'
	touch $@

test: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check service training emulator tests benchmarks

data/sysid.csv: $(STAMP)
	$(BIN)/python -m emulator generate --days 90 --seed 0 --out $@

demo: data/sysid.csv

clean:
	rm -rf data artifacts reports
