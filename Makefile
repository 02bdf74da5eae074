# `make test` and `make demo` each build .venv on a fresh machine (Python 3.11 with pip) first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DOCS_STAMP := $(VENV)/.docs-installed

.PHONY: test test-fast demo bench lint docs clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt -e '.[depth,dev,ray]'
	touch $(STAMP)

$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e '.[docs]'
	touch $(DOCS_STAMP)

# mypy reads [tool.mypy] in pyproject.toml: --strict on reptile_opt (the library's types are its contract).
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy --strict reptile_opt

# Two workers (pytest-xdist), a test module to a worker: module fixtures are built once, and the
# tests that start process groups meet through their own files, so they do not collide on ports.
test: lint
	HYPOTHESIS_PROFILE=ci $(PY) -m pytest -q -n 2 --dist loadscope

# The development loop: everything but the tests marked slow (real training runs, subprocesses).
test-fast: lint
	HYPOTHESIS_PROFILE=ci $(PY) -m pytest -q -n 2 --dist loadscope -m "not slow"

# The site (mkdocs.yml) into build/site; warnings are errors. The build reads local files only.
docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

demo: $(STAMP)
	$(VENV)/bin/depth-recipes demo

# Look at a report the way a reader opens it: REPORT=runs/demo/report.html make screenshot writes
# report.png beside it (headless Chromium from Debian: apt-get install chromium).
REPORT ?= runs/demo/report.html
screenshot:
	chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking \
		--disable-component-update --disable-sync --user-data-dir=$$(mktemp -d) --hide-scrollbars \
		--window-size=1280,3000 --screenshot=$(abspath $(basename $(REPORT))).png file://$(abspath $(REPORT))

bench: $(STAMP)
	$(PY) benchmarks/bench_meta_step.py
	$(PY) benchmarks/bench_recipes.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache .hypothesis
