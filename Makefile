# slam_py: the two commands that do everything on a fresh machine are `make demo` and
# `make test`; both set up .venv first when needed (tools/setup_env.sh, idempotent).
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
ISOLATED := tools/isolated.sh

.PHONY: setup demo test lint bench lock clean

setup:
	@bash tools/setup_env.sh

demo: setup
	$(VENV)/bin/slam_py demo

# Lint (ament's flake8 and pep257) and every test, inside a loopback-only network namespace.
test: setup
	$(ISOLATED) $(PY) -m pytest -q test

lint: setup
	$(ISOLATED) $(PY) -m pytest -q test/test_flake8.py test/test_pep257.py

# Benchmarks print tables against the peers (installed here only, never for the tests).
bench: setup
	@$(PY) -m pip install -q -r bench/requirements.txt > $(VENV)/bench-pip.log 2>&1 || \
	  { grep -v '^WARNING: Location' $(VENV)/bench-pip.log | tail -n 20; exit 1; }
	$(PY) bench/matcher.py
	$(PY) bench/grid.py
	$(PY) bench/slam.py
	$(PY) bench/loops.py
	$(PY) bench/wide_view_pose.py
	$(PY) bench/loop_phase.py
	$(PY) bench/increments.py
	$(PY) bench/localization.py
	$(ISOLATED) $(PY) bench/node.py

# Re-pin the transitive set after changing requirements.txt.
lock: setup
	@{ head -n 2 constraints.txt; $(PY) -m pip freeze --exclude-editable | \
	  grep -E '^[A-Za-z0-9.-]+==' | grep -E -v -f tools/not_on_pypi.txt; } > constraints.txt.new
	@mv constraints.txt.new constraints.txt

clean:
	rm -rf $(VENV) .cache build install log slam_py_demo
	find slam_py -name "*.nb[ic]" -delete
