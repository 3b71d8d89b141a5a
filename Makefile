# MeshGuard: `make demo` runs the system, `make test` runs every check. Both bootstrap .venv.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test check lint typecheck imports bench mutation clean browser-deps

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check --upgrade pip
	$(PY) -m pip install -q --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	bash deploy/demo.sh $(VENV)

lint: $(STAMP)
	$(VENV)/bin/ruff check meshguard/__init__.py meshguard/__main__.py common services tests bench

typecheck: $(STAMP)
	$(VENV)/bin/mypy

# the layers of pyproject.toml's [tool.importlinter]
imports: $(STAMP)
	$(VENV)/bin/lint-imports

check: lint typecheck imports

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
	$(PY) bench/controller_speed.py
	$(BENCH_VENV)/bin/python bench/tfd_speed.py
	$(PY) bench/control_micro.py --quick
	$(PY) bench/control_loop.py --quick

# mutation testing of common/ (pyproject.toml's [tool.mutmut]: which modules, which unit tests);
# not part of `make test`: ≈ 20 min on 2 cores. `make mutation` resumes an interrupted run;
# `$(VENV)/bin/mutmut browse` (or `mutmut show NAME`) shows the survivors.
MUTATION_STAMP := $(VENV)/.mutation-stamp
$(MUTATION_STAMP): $(STAMP)
	$(PY) -m pip install -q --disable-pip-version-check -e '.[test,mutation]'
	touch $@

mutation: $(MUTATION_STAMP)
	$(VENV)/bin/mutmut run
	@echo "per module: killed / timeout / survived / no tests / total"
	@$(VENV)/bin/mutmut results --all true | awk '{ split($$1, a, "."); m = a[2]; \
	    n[m]++; s[m " " $$2]++ } END { for (m in n) printf "%-18s %4d %4d %4d %4d %5d\n", m, \
	    s[m " killed"], s[m " timeout"], s[m " survived"], s[m " no"], n[m] }' | sort

clean:
	rm -rf $(VENV) $(BENCH_VENV) .mypy_cache .pytest_cache .ruff_cache .import_linter_cache mutants
