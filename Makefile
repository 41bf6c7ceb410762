# Everything a fresh machine with Python 3.11, git and make needs. `make run` and `make test`
# are the README's Quick start; both create .venv on first use.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# Debian's chromium, which the browser tests (tests/e2e/browser) drive through Playwright. Not a
# prerequisite when HYBRIDCAL_CHROMIUM names another one (or hides it: HYBRIDCAL_CHROMIUM=/nonexistent).
CHROMIUM := /usr/bin/chromium
BROWSER  := $(if $(HYBRIDCAL_CHROMIUM),,$(CHROMIUM))

.PHONY: run demo test test-postgres explore lint format bench bench-vision bench-supervisor bench-service clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# The main job: the operating-room service on the simulated robot and stereo camera (SQLite under
# build/run-data). Prints the dashboard and viewer URLs and a token for every role; Ctrl-C stops it.
run: $(STAMP)
	mkdir -p build/run-data
	$(BIN)/hybridcal serve --sim --data-dir build/run-data --create-tokens

# The offline pipeline without the service: 30 poses rendered into the simulated stereo camera,
# measured back from the images, identified; the Table 1 / Fig. 6 report.
demo: $(STAMP)
	rm -rf build/demo && mkdir -p build/demo
	$(BIN)/hybridcal simulate -o build/demo/sim.json --poses 30 --seed 1 --images build/demo/images
	$(BIN)/hybridcal remeasure build/demo/sim.json --stereo build/demo/images/stereo.yaml -o build/demo/measured.json
	$(BIN)/hybridcal calibrate build/demo/measured.json -o build/demo/result.json

# Installs Debian's chromium once if it is missing (as root, or with passwordless sudo); where
# neither is possible it says so, and the browser tests skip (CI sets HYBRIDCAL_REQUIRE_BROWSER=1:
# they fail there instead).
$(CHROMIUM):
	@skip() { echo "make: $$1: the browser tests (tests/e2e/browser) will be skipped"; exit 0; }; \
	if [ "$$(id -u)" = 0 ]; then sudo=; \
	elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then sudo="sudo -n"; \
	else skip "$(CHROMIUM) is missing, and installing it needs root or passwordless sudo"; fi; \
	command -v apt-get >/dev/null 2>&1 || skip "$(CHROMIUM) is missing, and there is no apt-get to install it"; \
	echo "make: installing Debian's chromium for the browser tests (apt-get install -y chromium)"; \
	apt="$$sudo env DEBIAN_FRONTEND=noninteractive apt-get"; \
	$$apt install -y -q chromium >/dev/null 2>&1 \
	  || { $$apt update -q >/dev/null && $$apt install -y -q chromium >/dev/null; } \
	  || skip "apt-get install -y chromium failed (see the output above)"

# Both cores: pytest-xdist, a module's tests (and all browser tests) on one process (tests/conftest.py).
# One BLAS thread per process: two workers and the services they start share two cores, and
# OpenBLAS's spinning threads made a numpy-heavy test 4x slower.
# The persistence tests also run on PostgreSQL: a throw-away cluster for the run (.ci/postgres
# maybe: installs Debian's PostgreSQL when it is missing and it can; where it cannot, those cases
# skip with the reason), unless HYBRIDCAL_TEST_POSTGRES_URL already names one.
test: $(STAMP) $(BROWSER)
	$(if $(HYBRIDCAL_TEST_POSTGRES_URL),,bash .ci/postgres maybe) env OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \
	  $(BIN)/python -m pytest -n 2 --dist loadgroup --durations=15

# `make test`, the PostgreSQL cases (tests/db_backends.py) required: where no cluster can be had,
# they fail instead of being skipped (as in CI).
test-postgres: $(STAMP)
	HYBRIDCAL_REQUIRE_POSTGRES=1 $(MAKE) test

# Property tests with new random examples (the suite itself draws the same ones on every run).
explore: $(STAMP)
	HYBRIDCAL_HYPOTHESIS_PROFILE=explore $(BIN)/python -m pytest tests/app/supervisor tests/app/api/test_fuzz.py

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format . && $(BIN)/ruff check --fix .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_identification.py

bench-vision: $(STAMP)
	$(BIN)/python benchmarks/bench_vision.py

bench-supervisor: $(STAMP)
	$(BIN)/python benchmarks/bench_supervisor.py

bench-service: $(STAMP)
	$(BIN)/python benchmarks/bench_service.py

clean:
	rm -rf $(VENV) build .pytest_cache
