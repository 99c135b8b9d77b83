# The two commands a newcomer needs: `make run` and `make test`. Both create .venv when needed.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install warm warm-kernels run test test-long lint bench clean browser architecture

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	$(MAKE) --no-print-directory warm-kernels
	touch $(STAMP)

install: $(STAMP)

# A few ticks of every shipped rig, on exact states and on its sensors, two at a time: numba compiles each
# rig's kernels into its cache ($$NUMBA_CACHE_DIR, by default ~/.cache/labd/numba; generated kernels in
# ~/.cache/labd/kernels) and labd remembers each config's DLA check (~/.cache/labd/memo), so that a lab's
# first run, and the tests, start at once instead of compiling for up to a minute. The logs go to a scratch directory. `make install` runs it; run it again after an upgrade.
WARM_RUNS := lab-cart:true lab-cart:false chapter3-cart:true chapter3-cart:false ball-beam:true \
	ball-beam:false rolling-wheel:true rolling-wheel:false
warm: $(STAMP)
	@$(MAKE) --no-print-directory warm-kernels

warm-kernels:
	@scratch=$$(mktemp -d) && cd "$$scratch" && printf '%s\n' $(WARM_RUNS) | xargs -P 2 -I{} sh -c \
		'rig=$${1%%:*}; exact=$${1#*:}; $(abspath $(BIN))/labd run trajectory --fast --duration 0.01 \
		--config $(abspath labd/configs)/$$rig.toml --set sim.exact_states=$$exact --json \
		--out "$$rig-$$exact.mcap" >/dev/null' _ {}; status=$$?; rm -rf "$$scratch"; exit $$status

run: $(STAMP)
	$(BIN)/labd run trajectory --backend sim --duration 60 --fast --plots runs/plots

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports
	$(BIN)/python tools/archgraph.py --check

# Debian's chromium for the dashboard's browser test: installed when missing and this user can (root and
# apt-get); quiet and idempotent. Without it the browser test is skipped and says why.
browser:
	@if [ ! -x /usr/bin/chromium ] && [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "make: installing Debian's chromium for the dashboard's browser test"; \
		( apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
			-o DPkg::Lock::Timeout=300 chromium ) >/dev/null 2>&1 \
			|| echo "make: chromium could not be installed; the browser test will be skipped"; \
	fi

# `make test`: lint, then every test but the longest and those paced by the host clock, spread over every
# core (pytest-xdist, a module per worker so module fixtures are built once, the longest modules handed out
# first: tests/conftest.py). Under 5 minutes on 2 cores with a warm venv.
test: lint browser
	$(BIN)/pytest -m "not realtime and not long" -n auto --dist loadfile --no-loadscope-reorder

# `make test-long`: the rest, which CI (.ci/run) runs after `make test`. First the longest runs (`long`:
# thesis-length reproductions, the wheel install, a daemon killed and restarted) over every core, then the
# tests paced by the host clock (`realtime`) one at a time and alone, so that their timing figures are not
# another test's load.
test-long: $(STAMP)
	$(BIN)/pytest -m "long and not realtime" -n auto --dist loadfile --no-loadscope-reorder
	$(BIN)/pytest -m realtime

# docs/architecture.md's package graphs, measured from the code (make lint fails when they are stale)
architecture: $(STAMP)
	$(BIN)/python tools/archgraph.py --write

bench: $(STAMP)
	$(BIN)/python -m bench

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
