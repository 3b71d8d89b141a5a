# MeshGuard: `make demo` runs the system, `make test` runs every check. Both bootstrap .venv.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test check lint typecheck bench clean browser-deps

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check --upgrade pip
	$(PY) -m pip install -q --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	bash deploy/demo.sh $(VENV)

lint: $(STAMP)
	$(VENV)/bin/ruff check common services tests bench

typecheck: $(STAMP)
	$(VENV)/bin/mypy

check: lint typecheck

# the dashboard's browser test needs Debian's chromium + chromium-driver (promtool optional)
browser-deps:
	bash scripts/ensure-chromium.sh

test: check browser-deps
	$(VENV)/bin/pytest

# tftb (the TFD baseline) needs numpy < 2, so the TFD bench gets a venv of its own
BENCH_VENV ?= .venv-bench
$(BENCH_VENV)/.installed-stamp: pyproject.toml
	test -x $(BENCH_VENV)/bin/python || python3 -m venv $(BENCH_VENV)
	$(BENCH_VENV)/bin/python -m pip install -q --disable-pip-version-check -e '.[test,bench]'
	touch $@

bench: $(STAMP) $(BENCH_VENV)/.installed-stamp
	$(PY) bench/plant_speed.py
	$(PY) bench/monitor_speed.py
	$(BENCH_VENV)/bin/python bench/tfd_speed.py
	$(PY) bench/control_loop.py --quick

clean:
	rm -rf $(VENV) $(BENCH_VENV) .mypy_cache .pytest_cache .ruff_cache
