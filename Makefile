# The two set-up commands of the README: `make demo` and `make test`.
# Both create or reuse .venv and install what they need.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Exact versions of every dependency (tools/write_constraints.py, `make lock`): CI and the sorter install
# the set the tests last passed with; an upgrade is a commit of this file.
CONSTRAINTS := constraints.txt
# Debian packages the tests use (independent Modbus client, real test data, camera simulator, MQTT broker).
# aravis-tools: the GigE Vision simulator arv-fake-gv-camera-0.8; gir1.2-aravis-0.8: the GenICam
# camera library; libgirepository1.0-dev libcairo2-dev pkg-config: to build PyGObject in the venv;
# mosquitto: the MQTT broker the telemetry tests start on 127.0.0.1;
# chromium chromium-driver: the headless browser the live view's page is tested in (selenium drives it).
APT_PACKAGES ?= opencv-doc mbpoll aravis-tools gir1.2-aravis-0.8 libgirepository1.0-dev libcairo2-dev pkg-config mosquitto \
  chromium chromium-driver

# NO_APT=1: leave the system's packages alone (make says what it would have installed).
NO_APT ?=

.PHONY: demo test test-export lint typecheck venv system-packages clean doc-tables install lock dist

# Order-only on system-packages: PyGObject (the aravis extra) builds against Debian's headers. Without
# them (not root, no apt) the rest installs and the Aravis tests skip, or fail under CI.
$(STAMP): pyproject.toml $(CONSTRAINTS) | system-packages
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip 'setuptools>=77'
	$(PY) -m pip install -q -c $(CONSTRAINTS) -e '.[dev,aravis]' || { echo "note: the aravis extra (PyGObject) did not install; GenICam cameras unavailable"; $(PY) -m pip install -q -c $(CONSTRAINTS) -e '.[dev]'; }
	touch $(STAMP)

venv: $(STAMP)

system-packages:
	@if [ -n "$(APT_PACKAGES)" ]; then \
	  missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	  if [ -n "$$missing" ]; then \
	    if [ -n "$(NO_APT)" ]; then \
	      echo "NO_APT=1: not installing the missing Debian packages:$$missing (tests that need them skip outside CI)"; \
	    elif command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	      echo "apt-get install:$$missing (Debian packages the tests use; NO_APT=1 skips this)"; \
	      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	    else echo "note: missing Debian packages:$$missing (tests that need them skip outside CI)"; fi; \
	  fi; \
	fi

demo: $(STAMP)
	$(VENV)/bin/gangue demo

lint: $(STAMP)
	$(VENV)/bin/ruff check appliance drivers calibration simulator lab tests tools
	$(VENV)/bin/ruff format --check appliance drivers calibration simulator lab tests tools
	$(VENV)/bin/mypy
	$(VENV)/bin/lint-imports --no-cache

# Two parts: the suite on TEST_WORKERS pytest-xdist workers (a file's tests stay on one worker, so a
# module's fixture runs once), then the tests marked serial alone, as their throughput figures need the
# machine to themselves. Exit status 5 (nothing collected) is a failure; the first failing part's status wins.
TEST_WORKERS ?= 2
test: $(STAMP) system-packages lint
	@rc=0; \
	$(PY) -m pytest -q -m "not export and not serial" -n $(TEST_WORKERS) --dist loadfile; r=$$?; [ $$r -eq 0 ] || rc=$$r; \
	$(PY) -m pytest -q -m "serial and not export" -p no:xdist; r=$$?; [ $$r -eq 0 ] || [ $$rc -ne 0 ] || rc=$$r; \
	if [ $$rc -eq 5 ]; then echo "pytest: no tests collected"; rc=1; fi; exit $$rc

# The unit, sysusers/tmpfiles entries, configuration, PLC contract files and models, as a package would
# place them (systemd/install.sh; DESTDIR=... stages a tree, PREFIX=/opt/gangue is the app's venv).
install:
	DESTDIR="$(DESTDIR)" PREFIX="$(or $(PREFIX),/opt/gangue)" PYTHON="$(PYTHON)" sh systemd/install.sh

# The wheel (models, configuration example, register map and DBC inside: setup.py) and the offline bundle
# dist/gangue-<version>-bundle.tar.gz: that wheel, a wheelhouse of every dependency at its constraints.txt
# version (downloaded here, for this machine's Python and architecture), the units and systemd/install.sh,
# which installs it on a sorter without network access (tools/bundle.py).
dist: $(STAMP)
	rm -rf build dist/wheelhouse dist/gangue_appliance-*.whl dist/gangue-*
	$(PY) -m pip wheel -q --no-deps --no-build-isolation -w dist .
	$(PY) -m pip download -q --only-binary=:all: -c $(CONSTRAINTS) -d dist/wheelhouse dist/gangue_appliance-*.whl
	$(PY) tools/bundle.py --wheelhouse dist/wheelhouse --out dist

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache

# The generated tables of docs/integrator.md (register map, CAN frames) and docs/benchmark.md (the
# committed benchmark summary); tests check they are current.
doc-tables: $(STAMP)
	$(PY) tools/update_doc_tables.py

# Model tooling (torch CPU build from this machine's disk, never imported by the service).
EXPORT_VENV := .venv-export
$(EXPORT_VENV)/.installed: pyproject.toml $(CONSTRAINTS)
	test -x $(EXPORT_VENV)/bin/python || $(PYTHON) -m venv $(EXPORT_VENV)
	$(EXPORT_VENV)/bin/pip install -q -c $(CONSTRAINTS) torch==2.13.0
	$(EXPORT_VENV)/bin/pip install -q -c $(CONSTRAINTS) -e '.[export,dev]' torch==2.13.0
	touch $@

test-export: $(EXPORT_VENV)/.installed
	$(EXPORT_VENV)/bin/python -m pytest -q -m export

# Re-resolve every dependency (runtime, dev, aravis, export) in one fresh environment, unconstrained, and
# write the exact versions to constraints.txt. A deliberate upgrade: run make test and make test-export
# on the result before committing it.
LOCK_VENV := .venv-lock
lock:
	rm -rf $(LOCK_VENV)
	$(PYTHON) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/pip install -q --upgrade pip
	$(LOCK_VENV)/bin/pip install -q torch==2.13.0
	$(LOCK_VENV)/bin/pip install -q -e '.[dev,aravis,export]' torch==2.13.0
	$(LOCK_VENV)/bin/python tools/write_constraints.py > $(CONSTRAINTS).new
	mv $(CONSTRAINTS).new $(CONSTRAINTS)
	rm -rf $(LOCK_VENV)
