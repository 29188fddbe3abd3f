# eomc: `make demo` and `make test` work on a fresh clone (they create .venv when it is missing).
# They install the tested dependency set pinned in constraints.txt (`make lock` refreshes it);
# `make test-latest` runs the suite against freshly resolved versions in .venv-latest.
PYTHON ?= python3
# small matrices: one BLAS thread is much faster than two contending ones on this 2-core box
export OPENBLAS_NUM_THREADS ?= 1
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.eomc-installed
LOCK   := constraints.txt
EXTRAS := derive,test,docs,lint
comma  := ,
LATEST := .venv-latest
GENERATED ?= generated
MODELS := $(notdir $(patsubst %/manifest.json,%,$(wildcard $(GENERATED)/*/manifest.json)))
SOURCES := $(filter-out __init__,$(basename $(notdir $(wildcard derive/models/*.py))))
TMPGEN := $(shell mktemp -u /tmp/eomc-check-XXXXXX)

.DELETE_ON_ERROR:
.PHONY: demo test test-all test-latest lock docs models check-generated lib bench reports clean-lib help

help:
	@echo "make demo | test | test-all | test-latest | lock | docs | models | check-generated | lib | bench | reports"

# The lock is a constraints file: pip installs the project with its extras and takes every
# version from the lock (a package not listed there, e.g. on another Python, resolves freely).
$(STAMP): pyproject.toml $(LOCK)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c $(LOCK) -e ".[$(EXTRAS)]"
	@touch $(STAMP)

demo: $(STAMP)   ## the main job on the committed generated models
	$(PY) -m runtime demo

test: $(STAMP)   ## the whole suite except @pytest.mark.slow
	$(PY) -m pytest -q

test-all: $(STAMP)   ## everything, including the slow exhaustive checks
	$(PY) -m pytest -q -m "slow or not slow"

test-latest:   ## the suite against the newest releases the pyproject ranges allow (drift seen early; PYTEST_ARGS=... to select)
	@test -x $(LATEST)/bin/python || $(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install -q --upgrade pip
	$(LATEST)/bin/python -m pip install -q --upgrade --upgrade-strategy eager -e ".[$(EXTRAS)]"
	@grep -E '^[A-Za-z0-9]' $(LOCK) | tr 'A-Z_' 'a-z-' | sort > $(LATEST)/lock.txt
	@$(LATEST)/bin/python -m pip freeze --exclude-editable | tr 'A-Z_' 'a-z-' | sort > $(LATEST)/now.txt
	@echo "versions that differ from the lock (< lock, > now):"; \
	  diff $(LATEST)/lock.txt $(LATEST)/now.txt | grep '^[<>]' || echo "  none"
	$(LATEST)/bin/python -m pytest -q -p no:cacheprovider $(PYTEST_ARGS)

lock: $(STAMP)   ## re-resolve the newest versions the pyproject ranges allow into constraints.txt
	$(PY) -m pip install -q pip-tools
	$(PY) -m piptools compile --quiet --upgrade --strip-extras --no-emit-index-url --no-emit-find-links \
	  --pip-args "--isolated" $(foreach e,$(subst $(comma), ,$(EXTRAS)),--extra $(e)) --output-file $(LOCK) pyproject.toml
	$(MAKE) $(STAMP)

docs: $(STAMP)   ## the documentation site into docs/_build/html (read afresh: warnings are errors)
	$(PY) -m sphinx -E -W --keep-going -q -b html docs docs/_build/html

models: $(STAMP)   ## regenerate generated/ (skips models whose derive/ sources are unchanged)
	$(PY) -m derive

check-generated: $(STAMP)   ## regenerate into a temp folder and compare byte for byte
	$(PY) -m derive --force --out $(TMPGEN)
	@test "$(sort $(MODELS))" = "$(sort $(SOURCES))" || { echo "generated/ holds [$(MODELS)] but derive/models has [$(SOURCES)]: run make models"; rm -rf $(TMPGEN); exit 1; }
	@for m in $(SOURCES); do diff -r $(GENERATED)/$$m $(TMPGEN)/$$m -x 'lib*' -x '*.o' -x '__pycache__' -x 'timings.json' || { echo "$(GENERATED)/$$m is not current: run make models"; rm -rf $(TMPGEN); exit 1; }; done
	@rm -rf $(TMPGEN); echo "generated/ is current"

# make lib: `eomc build` (runtime/build.py) on every model of $(GENERATED): each generated C file (one per
# function) into its object beside it, in parallel, only those whose object is older than its C (regeneration
# keeps the modification time of a file whose bytes did not change), linked into $(GENERATED)/<m>/lib<m>.so
# and stamped with the sha256sum of the C sources it was built from (the runtime compares the stamp with the
# manifest). `make -n lib` prints the compiler commands it would run.
LIB_CC     ?= gcc
LIB_CFLAGS ?= -O3 -fPIC -Wall
LIB_JOBS   ?= $(shell nproc 2>/dev/null || echo 2)
DRY_RUN    := $(if $(findstring n,$(firstword -$(MAKEFLAGS))),--dry-run)

lib:   ## compile each model's generated C into a shared library the runtime picks up (eomc build)
	+@$(if $(MODELS),$(PY) -m runtime build $(DRY_RUN) --jobs $(LIB_JOBS) --cc '$(LIB_CC)' --cflags '$(LIB_CFLAGS)' \
	  $(addprefix $(GENERATED)/,$(MODELS)),echo "no generated models in $(GENERATED)")

clean-lib:
	rm -f $(GENERATED)/*/lib*.so $(GENERATED)/*/lib*.so.tmp $(GENERATED)/*/lib*.so.sha256 $(GENERATED)/*/*.o

bench: $(STAMP) lib   ## side-by-side timings (never asserted in tests)
	$(PY) bench/calls.py
	$(PY) bench/derive_stages.py
	$(PY) bench/scaling.py
	$(PY) bench/leonard_sweep.py
	@test -f bench/homer_robustness.py && $(PY) bench/homer_robustness.py || true
	$(PY) -m pip install -q "do-mpc>=5" || echo "do-mpc not installable: its column is skipped"
	$(PY) bench/mpc.py
	$(PY) bench/mpc_c.py

reports: $(STAMP)   ## full thesis reproductions into reports/
	$(PY) -m runtime report leonard --out reports/leonard
	$(PY) -m runtime report homer --out reports/homer
	$(PY) -m runtime report mpc --out reports/mpc
	$(PY) -m runtime report whipple --out reports/whipple
