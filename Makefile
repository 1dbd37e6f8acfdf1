# The two commands a newcomer needs:  `make demo` (the whole pipeline on the built-in house) and `make test`.
# Every stage is a file target, so re-running skips the stages whose outputs are up to date.
# Another building: make demo ENVELOPE=my_envelope.npz DISTURBANCES=my_disturbances.csv LOOP_START=<a time of the
# CSV after the identification's 90 days from its first row> (docs/emulator.md, "Disturbance files")
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
PY     := $(BIN)/python
STAMP  := $(VENV)/.installed-stamp

ENVELOPE     ?=
DISTURBANCES ?=
PLANT        := $(if $(ENVELOPE),--envelope $(ENVELOPE) --disturbances $(DISTURBANCES),)
SYSID_DAYS   ?= 90
LOOP_DAYS    ?= 14
LOOP_START   ?= 2026-01-10
# Extra options of all three `python -m emulator loop` runs, e.g. LOOP_OPTIONS="--timezone UTC-09:00" when a
# disturbance CSV (which carries no station offset) is in another zone than the occupants' UTC schedule assumes,
# or "--occupied 20 23".
LOOP_OPTIONS ?=
SEED         ?= 0
# Extra options of `python -m training policy`, e.g. POLICY_ARGS="--ensemble 1" (one policy: ~4 min faster), and of
# `python -m training sysid`, e.g. SYSID_ARGS="--window 96".
POLICY_ARGS  ?=
SYSID_ARGS   ?=
# Extra options of `python -m emulator generate`, e.g. GENERATE_ARGS="--weather station.epw" (give the loops the
# same file: LOOP_OPTIONS="--weather station.epw") or "--utc-offset-h 1" for a disturbance CSV.
GENERATE_ARGS ?=

# Each stage also depends on a file in $(SETTINGS) that holds the variables it runs with and is rewritten only when
# one of them changed, so a changed ENVELOPE, SEED, LOOP_START, POLICY_ARGS, ... re-runs exactly the stages it
# affects (and those after them). $(call settings,STAGE,VARIABLE NAMES) expands to that file's path.
# Under `make -n` a changed setting is not written; the stage then depends on a missing, always-remade file. Goals
# that run no stage (test, lint, install, clean) write none either, so `make test` between two runs changes nothing.
SETTINGS := .make-settings
DRY_RUN  := $(findstring n,$(filter-out --%,$(firstword -$(MAKEFLAGS))))$\
            $(if $(filter-out test lint install clean,$(or $(MAKECMDGOALS),demo)),,n)
_same     = $(and $(findstring $(1),$(2)),$(findstring $(2),$(1)))
_values   = v:$(foreach name,$(1),$(name)=$($(name));)
settings  = $(shell mkdir -p $(SETTINGS))$(if $(call _same,$(call _values,$(2)),$(file <$(SETTINGS)/$(1))),$\
            $(SETTINGS)/$(1),$(if $(DRY_RUN),$(SETTINGS)/$(1).changed,$\
            $(file >$(SETTINGS)/$(1),$(call _values,$(2)))$(SETTINGS)/$(1)))

DATA    := data/sysid.csv
SSM     := artifacts/ssm/metrics.json
POLICY  := artifacts/policy.onnx
REPORTS := reports/dpc/kpis.json reports/rbc/kpis.json reports/mpc/kpis.json

.PHONY: demo test install lint data ssm policy loop clean
# a stage that fails (or a loop that ends early) leaves no up-to-date-looking output for the next run to skip
.DELETE_ON_ERROR:

$(SETTINGS)/%.changed: ;

demo: reports/comparison.txt
	@cat reports/comparison.txt

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip >/dev/null
	$(BIN)/pip install -e '.[service,emulator,training,dev]'
	touch $@

test: $(STAMP)
	$(PY) -m pytest

lint: $(STAMP)
	$(BIN)/ruff check service training emulator tests benchmarks scripts deploy

data: $(DATA)
ssm: $(SSM)
policy: $(POLICY)
loop: $(REPORTS)

# the install is an order-only prerequisite: a re-install (say, a changed pyproject.toml) re-runs no stage
$(DATA): $(ENVELOPE) $(DISTURBANCES) $(call settings,data,SYSID_DAYS SEED ENVELOPE DISTURBANCES GENERATE_ARGS) | $(STAMP)
	$(PY) -m emulator generate --days $(SYSID_DAYS) --seed $(SEED) $(PLANT) $(GENERATE_ARGS) --out $@

$(SSM): $(DATA) $(call settings,ssm,SEED SYSID_ARGS)
	$(PY) -m training sysid --data $(DATA) --seed $(SEED) $(SYSID_ARGS) --out artifacts/ssm

$(POLICY): $(SSM) $(call settings,policy,SEED POLICY_ARGS)
	$(PY) -m training policy --ssm artifacts/ssm --seed $(SEED) $(POLICY_ARGS) --out $@

LOOP_ARGS := --days $(LOOP_DAYS) --start $(LOOP_START) --seed $(SEED) $(PLANT) $(LOOP_OPTIONS)

reports/dpc/kpis.json: $(POLICY) $(call settings,dpc,LOOP_ARGS)
	$(PY) scripts/with_service.py --model-dir artifacts --log reports/service.log -- \
	    $(PY) -m emulator loop --controller dpc --url {url} --model policy $(LOOP_ARGS) --out reports/dpc

reports/rbc/kpis.json: $(ENVELOPE) $(DISTURBANCES) $(call settings,rbc,LOOP_ARGS) | $(STAMP)
	$(PY) -m emulator loop --controller rbc $(LOOP_ARGS) --out reports/rbc

reports/mpc/kpis.json: $(ENVELOPE) $(DISTURBANCES) $(call settings,mpc,LOOP_ARGS) | $(STAMP)
	$(PY) -m emulator loop --controller mpc $(LOOP_ARGS) --out reports/mpc

# into the file, not through a pipe (whose status would be tee's): a failing compare leaves no comparison.txt
reports/comparison.txt: $(REPORTS)
	$(PY) -m emulator compare reports/dpc reports/rbc reports/mpc --plot reports/comparison.png > $@

clean:
	rm -rf data artifacts reports $(SETTINGS)
