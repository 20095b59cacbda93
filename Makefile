# vaicam — every target sets up .venv/ first when needed.
PY      := .venv/bin/python
VAICAM  := .venv/bin/vaicam
PROFILE ?= paper
OUT     ?= results/$(PROFILE)
STAMP   := .venv/.installed

.PHONY: setup test lint reproduce demo bench clean

$(STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	# torch first, pinned: an unpinned torch pulls a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev,pin,eco,ray]'
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m ruff check src tests
	$(PY) -m pytest -q

lint: $(STAMP)
	$(PY) -m ruff check src tests

# The main job: the whole study (datasets, models, Experiments I and II, report).
reproduce: $(STAMP)
	$(VAICAM) reproduce --profile $(PROFILE) --out $(OUT)

# One DFC episode with a plot.
demo: $(STAMP)
	$(VAICAM) simulate --controller dfc --speed 0.1 --length 1.2 --force-mean 12 \
	    --force-amp 4 --force-freq 0.2 --seed 0 --out runs/demo --plot

bench: $(STAMP)
	$(VAICAM) bench --out results/bench.json

clean:
	rm -rf runs results .pytest_cache .ruff_cache
