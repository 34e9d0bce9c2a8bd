# Everything a fresh machine with only Python 3.11+ needs: `make demo`, `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench lint clean wheels soak fuzz compiled up down report

# netem (netem/pyproject.toml) is a project of its own that wiremote depends on: both are installed.
$(STAMP): pyproject.toml netem/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e './netem[test]' -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/wiremote run --duration 20

test: lint
	$(BIN)/python -m pytest -q

# The compose stack (docker-compose.yml) on this machine, a fresh one included: `make up` installs
# what is missing (root with apt-get: podman, runc, ...), builds the image once (its base offline
# with mmdebstrap when no registry answers), runs the experiment and says where its results are;
# `make report` reads them again; `make down` removes containers, network and the runs volume.
# Docker Engine is used where `docker info` answers, podman otherwise. See deploy/compose.sh.
up: $(STAMP)
	deploy/compose.sh up

report: $(STAMP)
	deploy/compose.sh report

down: $(STAMP)
	deploy/compose.sh down

# The build context of the image (Dockerfile) for a plain `docker compose up`: wiremote's wheel
# and its dependencies', and a key and a control token (0600) for the compose secrets if there
# are none.
wheels: $(STAMP)
	$(BIN)/python deploy/wheels.py wheels
	deploy/compose.sh secrets

# A long soak with the default fault schedule (10 minutes of faults and recoveries).
soak: $(STAMP)
	$(BIN)/wiremote soak --duration 600 --out runs/soak-$$(date +%Y%m%d-%H%M%S)

# Long, random property testing of every parser of outside input (the suite runs them derandomized).
fuzz: $(STAMP)
	HYPOTHESIS_PROFILE=fuzz $(BIN)/python -m pytest -q tests/fuzz netem/tests/test_profile.py tests/wire/test_codec.py

# Optional: the simulator's pure packages compiled with mypyc into build/compiled/ (the source tree
# stays pure Python, the default). Use: PYTHONPATH=build/compiled $(BIN)/wiremote sim ...
compiled: $(STAMP)
	$(BIN)/python deploy/build_compiled.py

# The proxy's benchmark uses tcpdump, iperf3 and socat: installed where we may (root with
# apt-get), otherwise said once; its rows for a missing tool say so and the rest still run.
BENCH_TOOLS = tcpdump iperf3 socat
# Which benchmarks (bench/bench_NAME.py), e.g. make bench BENCH="sweep services"; empty: all of them.
BENCH ?=

bench: $(STAMP)
	@missing=$$(for t in $(BENCH_TOOLS); do command -v $$t >/dev/null || echo $$t; done); \
	if [ -n "$$missing" ] && [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null || true; \
	fi; \
	for t in $(BENCH_TOOLS); do command -v $$t >/dev/null || echo "bench: $$t not installed (apt-get install $$t): its rows are skipped"; done
	$(BIN)/python bench/run_all.py $(BENCH)

# Style, the layers' import contracts (pyproject [tool.importlinter]) and the types.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports --no-cache
	$(BIN)/mypy

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis .mypy_cache
