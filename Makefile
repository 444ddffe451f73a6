# cbctcal: two commands on a fresh machine (`make demo`, `make test`); both set themselves up.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.cbctcal-installed
DEMO := demo_out
# the cho24 wire (0.2 mm, at x = z = 14.14 mm) on a fine grid: 0.15 mm voxels
WIRE_REGION := --size 96 160 96 --voxel 0.15 --center 14.14 0 14.14

.PHONY: demo test test-fast fuzz bench sample-data experiment clean help

help:
	@echo "make demo         set up, then run the pipeline on the bundled phantom and print the summary"
	@echo "make test         set up, then run the test suite"
	@echo "make test-fast    set up, then run the unit tests only (pytest -m 'not slow', under a minute)"
	@echo "make fuzz         set up, then run the fuzz suite with 20x its cases (FUZZ_SCALE=20) and print the counts"
	@echo "make bench        set up, then run the benchmarks (bench/bench_*.py)"
	@echo "make sample-data  regenerate sample_data/ with cbctcal simulate"
	@echo "make experiment   set up, then reproduce the paper's single-BB comparison in simulation (a few minutes)"

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "cbctcal needs Python >= 3.11"'
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

# the unit tests only (no RTK, no end-to-end runs, no fuzz: the tests marked slow), under a minute
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

FUZZ_SCALE ?= 20
FUZZ_REPORT := $(or $(TMPDIR),/tmp)/cbctcal-fuzz-report.json
fuzz: $(STAMP)
	rm -f $(FUZZ_REPORT)
	CBCTCAL_FUZZ_SCALE=$(FUZZ_SCALE) CBCTCAL_FUZZ_REPORT=$(FUZZ_REPORT) $(BIN)/python -m pytest -q -s \
		-p no:cacheprovider tests/test_fuzz.py; rc=$$?; \
	$(BIN)/python -c 'import json; d = json.load(open("$(FUZZ_REPORT)")); \
		print("fuzz counts: cases %(cases)s, refused (exit 2) %(exit2)s, exit 1 %(exit1)s, ok %(ok)s, " \
		"tracebacks %(tracebacks)s, signals %(signals)s, oracle failures %(oracle)s" % {k: d.get(k, 0) for k in \
		("cases", "exit2", "exit1", "ok", "tracebacks", "signals", "oracle")})' || echo "fuzz: no report (the run died: a signal?)"; \
	exit $$rc

demo: $(STAMP)
	@mkdir -p $(DEMO)
	$(BIN)/cbctcal info sample_data/scan_small.h5
	$(BIN)/cbctcal detect sample_data/scan_small.h5 -o $(DEMO)/bbs.h5 --force
	$(BIN)/cbctcal calibrate $(DEMO)/bbs.h5 -o $(DEMO)/flexmap.h5 --force
	$(BIN)/cbctcal reconstruct sample_data/scan_small.h5 --geometry $(DEMO)/flexmap.h5 -o $(DEMO)/volume.h5 --force
	@# the wire region, calibrated and nominal
	$(BIN)/cbctcal reconstruct sample_data/scan_small.h5 --geometry $(DEMO)/flexmap.h5 $(WIRE_REGION) \
		-o $(DEMO)/wire.h5 --force --quiet
	$(BIN)/cbctcal reconstruct sample_data/scan_small.h5 --geometry nominal $(WIRE_REGION) \
		-o $(DEMO)/wire_nominal.h5 --force --quiet
	$(BIN)/cbctcal qa $(DEMO)/wire_nominal.h5
	$(BIN)/cbctcal qa $(DEMO)/volume.h5 $(DEMO)/wire.h5 --fwhm-max 1.0 --bb-error-max 0.5 -o $(DEMO)/qa.json --force

bench: $(STAMP)
	@failed=""; for f in bench/bench_*.py; do echo "== $$f"; $(BIN)/python $$f || failed="$$failed $$f"; done; \
	if [ -n "$$failed" ]; then echo "benchmarks with a target not met:$$failed"; exit 1; fi

sample-data: $(STAMP)
	$(BIN)/cbctcal simulate --views 36 --cols 320 --rows 320 --pitch 0.8 --flexmap linac --seed 0 \
		-o sample_data/scan_small.h5 --force --quiet

experiment: $(STAMP)
	@echo "== a linac with its usual flex (the default scenario)"
	$(BIN)/cbctcal experiment
	@echo "== a deliberately perturbed orbit, as on the paper's bench (C-arm flexmap x 3)"
	$(BIN)/cbctcal experiment --flexmap carm --flex-scale 3

clean:
	rm -rf $(DEMO) .pytest_cache
