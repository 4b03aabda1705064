# Each target delegates to scripts/dev.py, which creates/updates .venv first.
# Extra arguments: make test ARGS="-k udp -x", make demo ARGS="--drones 3".
PYTHON ?= python3
DEV := $(PYTHON) scripts/dev.py
ARGS ?=

.PHONY: demo test check bench clean

demo:
	$(DEV) demo $(ARGS)

test:
	$(DEV) test $(ARGS)

check:
	$(DEV) check

# runs every bench/bench_*.py
bench:
	$(DEV) bench $(ARGS)

clean:
	$(DEV) clean
