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
# not part of `make test`: 2494 mutants (the 1814 of allocation, actuators, fault detection,
# harmonic control and gear metrics took 32 min with one worker on a loaded 2-core machine).
# `make mutation` resumes an interrupted run; MUTMUT_ARGS="--max-children 1" limits the workers,
# and mutant names select some (MUTMUT_ARGS='"meshguard.common.dsp.gear_metrics.*"');
# `$(VENV)/bin/mutmut browse` (or `mutmut show NAME`) shows the survivors. PYTHONPATH is dropped
# so that `meshguard` can only come from mutants/ (mutmut puts it first on sys.path). The table,
# per module of common/: score = (killed + timeout) / total; "other" is no tests, not checked,
# suspicious, ...
MUTATION_STAMP := $(VENV)/.mutation-stamp
MUTMUT_ARGS ?=
$(MUTATION_STAMP): $(STAMP)
	$(PY) -m pip install -q --disable-pip-version-check -e '.[test,mutation]'
	touch $@

mutation: $(MUTATION_STAMP)
	env -u PYTHONPATH $(VENV)/bin/mutmut run $(MUTMUT_ARGS)
	@printf "%-28s %7s %7s %8s %6s %6s %7s\n" module killed timeout survived other total score
	@env -u PYTHONPATH $(VENV)/bin/mutmut results --all true | awk '{ \
	    name = $$1; sub(/:$$/, "", name); status = $$0; sub(/^[^:]*: /, "", status); \
	    n = split(name, part, "."); m = ""; \
	    for (i = 1; i <= n && part[i] !~ /^x(_|ǁ)/; i++) m = (m == "" ? part[i] : m "." part[i]); \
	    sub(/^meshguard[.]common[.]/, "", m); total[m]++; \
	    if (status == "killed" || status == "timeout" || status == "survived") s[m, status]++; \
	    else s[m, "other"]++ } \
	  END { for (m in total) printf "%-28s %7d %7d %8d %6d %6d %6.1f%%\n", m, s[m, "killed"], \
	    s[m, "timeout"], s[m, "survived"], s[m, "other"], total[m], \
	    100 * (s[m, "killed"] + s[m, "timeout"]) / total[m] }' | sort

clean:
	rm -rf $(VENV) $(BENCH_VENV) .mypy_cache .pytest_cache .ruff_cache .import_linter_cache mutants
