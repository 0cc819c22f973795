# The two commands of the README: `make run` and `make test`. Each sets up
# .venv first from this project's own files, so a fresh machine needs only
# python3 (>= 3.11), gcc and cmake.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
OUT    ?= out

.PHONY: setup bytecode run test test-vcan bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	# MAVProxy, a real ground station for the tests; without its GUI dependencies
	# (its wheel asks for vtk and opencv, which the console does not use)
	$(PY) -m pip install --quiet --no-deps mavproxy==1.8.75 && \
	  $(PY) -m pip install --quiet defusedxml pyserial pynmeagps
	# the CAN bus broker in C (cached; nodes fall back to the Python broker without a compiler)
	$(PY) -m hil.canbus.broker_build
	# the compiled hot paths (cached; the pure-Python paths run without a compiler or with DDMR_HIL_NATIVE=off)
	$(PY) -m hil.wire_native
	# the controller node's step on received frames in C (cached; its Python twin runs without it)
	$(PY) -m hil.node_native
	$(PY) -m plant_fmu.fmi_native
	# the recorder's hot path in C (cached; the Recorder falls back to its Python twin without it)
	$(PY) -m logs.rowwriter
	# the reader's chunk scan and row decoder in C (cached; logs.reader falls back to its Python path without it)
	$(PY) -m logs.read_native
	# the broker-less shm: bus in C (cached; without a compiler it refuses to open, naming socket: instead)
	$(PY) -m hil.canbus.shm
	# the mesh: bus's per-frame send and receive in C (cached; its Python twin runs without it)
	$(PY) -m hil.canbus.mesh
	touch $(STAMP)

# the project's bytecode, compiled ahead (only what changed): where PYTHONDONTWRITEBYTECODE is set, as on CI,
# every process would otherwise compile its imports from source at each start (0.2 s a process, two a run)
bytecode: setup
	$(PY) -m compileall -q -j 0 hil controller logs plant_fmu ddmr_build ddmr_errors bench

# the main job: the seed paper's five studies over the full stack, judged, with a report
run: setup bytecode
	$(VENV)/bin/ddmr-hil paper -o $(OUT)/paper

test: setup bytecode
	$(PY) -m pytest -q

# the SocketCAN tests (marked socketcan, in these files) on vcan0 in a throwaway Linux VM
# (.ci/vcan-vm: QEMU, Debian's kernel), where a skip fails; without qemu and root to install
# it, skipped with a line saying why. Only these files are collected: Python is slow there.
SOCKETCAN_TESTS := tests/test_canbus_socketcan.py tests/test_canbus_spec.py
test-vcan: setup
	.ci/vcan-vm --skip-if-unavailable --timeout 1200 -e DDMR_REQUIRE_SOCKETCAN=1 -- \
	  $(PY) -m pytest -q -m socketcan -p no:cacheprovider $(SOCKETCAN_TESTS)

bench: setup bytecode
	$(PY) -m bench --json bench.json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache out bench.json
