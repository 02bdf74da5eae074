# `make test` and `make demo` each build .venv on a fresh machine (Python 3.11 with pip) first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test test-fast demo bench lint docs screenshot screens clean

# uv installs the 6 GB of wheels (torch's CUDA build among them) in parallel: about 30 s, where pip
# takes 1.5-2.5 minutes; --compile-bytecode, since this environment may not write .pyc files later.
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q uv
	$(VENV)/bin/uv pip install -q --compile-bytecode --python $(PY) -c constraints.txt -e '.[depth,dev,ray,docs]'
	touch $(STAMP)

# mypy reads [tool.mypy] in pyproject.toml: --strict on reptile_opt (the library's types are its contract).
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy --strict reptile_opt

# Two workers (pytest-xdist), a test module to a worker: module fixtures are built once, and the
# tests that start process groups meet through their own files, so they do not collide on ports.
test: lint
	HYPOTHESIS_PROFILE=ci $(PY) -m pytest -q -n 2 --dist loadgroup

# The development loop: everything but the tests marked slow (real training runs, subprocesses).
test-fast: lint
	HYPOTHESIS_PROFILE=ci $(PY) -m pytest -q -n 2 --dist loadgroup -m "not slow"

# The site (mkdocs.yml) into build/site; warnings are errors. The build reads local files only.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

demo: $(STAMP)
	$(VENV)/bin/depth-recipes demo

# Look at a page the way a reader opens it: REPORT=runs/demo/report.html make screenshot writes
# report.png beside it (headless Chromium from Debian: apt-get install chromium); WINDOW=1280,800
# for the first screen only. `make screens` shows the README's and docs/results.md's first screens
# (build/readme.png, build/site/results.png).
REPORT ?= runs/demo/report.html
WINDOW ?= 1280,3000
CHROMIUM := chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
	--disable-background-networking --disable-component-update --disable-sync --hide-scrollbars
screenshot:
	$(CHROMIUM) --user-data-dir=$$(mktemp -d) --window-size=$(WINDOW) \
		--screenshot=$(abspath $(basename $(REPORT))).png file://$(abspath $(REPORT))

screens: docs
	$(PY) -m markdown -x tables -x fenced_code README.md > build/readme.body.html
	(echo "<!doctype html><meta charset='utf-8'><style>body{font-family:sans-serif;max-width:880px;margin:2em auto}"; \
	 echo "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 6px}</style>"; \
	 cat build/readme.body.html) > build/readme.html
	$(MAKE) screenshot REPORT=build/readme.html WINDOW=1280,800
	$(MAKE) screenshot REPORT=build/site/results.html WINDOW=1280,800

bench: $(STAMP)
	$(PY) benchmarks/bench_meta_step.py
	$(PY) benchmarks/bench_recipes.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache .hypothesis
