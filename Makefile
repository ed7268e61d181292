# Set-up and the two entry points of the README. Everything installs into .venv at the
# checkout's root; torch comes as the CPU build 2.13.0 (no multi-GB CUDA download).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.facefactor-installed
DEMO_DIR ?= $(HOME)/.cache/facefactor/demo
# three.js for the browser viewer (facefactor serve): the npm package three at this exact version,
# installed into the venv (never into the repository); facefactor.viz.viewer.THREE_VERSION matches.
THREE_VERSION := 0.187.0
VIEWER_JS := $(VENV)/share/facefactor-viewer
THREE_STAMP := $(VIEWER_JS)/.three-$(THREE_VERSION)

.PHONY: setup viewer-js demo test bench-io clean

$(STAMP): pyproject.toml constraints.txt setup.py src/facefactor/geometry/_ckernels.c
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --disable-pip-version-check -c constraints.txt "torch==2.13.0"
	$(PIP) install --quiet --disable-pip-version-check -c constraints.txt -e ".[dev]"
	touch $(STAMP)

$(THREE_STAMP): | $(STAMP)
	@if command -v npm >/dev/null 2>&1; then \
		npm install --no-audit --no-fund --no-save --silent --prefix $(VIEWER_JS) three@$(THREE_VERSION) \
		&& touch $@; \
	else \
		echo "note: npm not found, so three.js is not installed: facefactor serve (the browser viewer)" \
		     "needs it; install Node.js and npm, then run make setup again" >&2; \
	fi

viewer-js: $(THREE_STAMP)

setup: $(STAMP) $(THREE_STAMP)

demo: $(STAMP)
	$(VENV)/bin/facefactor demo --out $(DEMO_DIR)

test: $(STAMP) $(THREE_STAMP)
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) .pytest_cache
