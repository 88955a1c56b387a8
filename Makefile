# Two entry points for a fresh machine (see README quick start):
#   make demo   - set up .venv, build the FMUs, run the paper's scenarios into out/ and the
#                 multibody validation into out/validate/
#   make test   - set up .venv and run the test suite
#   make mutation - seed single errors into a copy of the tree and report which the tests catch (not CI)
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python

.PHONY: demo test venv mutation

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip >/dev/null

venv: $(PY)
	$(PY) -m pip install ".[test]"

demo: venv
	$(PY) build_fmu.py --out build/
	$(PY) -m harness paper --out out/ --beyond-paper
	$(PY) -m harness validate --out out/validate

test: venv
	$(PY) -m pytest -q

mutation: venv
	$(PY) dev/mutation.py
