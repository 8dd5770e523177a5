# heli_2dof: `make demo` runs the paper's experiment (continuous time), its comparison report,
# a 200-scenario campaign of the sampled-data design at 1 kHz, the experiment through the node
# graph in lockstep and a real-time run of the graph; `make test` runs the test suite,
# `make colcon-check` builds the package with colcon and finds its executables the way
# `ros2 run` does.  All create .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out/paper
# colcon-check's workspace (build/, install/, log/ under it); inside the gitignored build/.
COLCON_BASE ?= build/colcon-check

export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export MPLBACKEND := Agg

.PHONY: venv demo test test-graph check colcon-check bench clean

venv: $(STAMP)

$(STAMP): requirements.txt requirements-test.txt setup.py
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements.txt -r requirements-test.txt
	$(BIN)/python -m pip install --quiet --no-deps -e .
	touch $(STAMP)

# The node-graph step: lockstep through the composed graph.  The default is the sampled-data
# design at 1 kHz (7000 steps per run); GRAPH_CONFIG=config/paper.yaml GRAPH_RATE=10000 runs the
# paper's gains at the 10 kHz they need when sampled (ten times the steps: several minutes).
GRAPH_DURATION ?= 7
GRAPH_CONFIG ?= config/realtime.yaml
GRAPH_RATE ?= 1000

SWEEP_OUT ?= out/sweep

demo: $(STAMP)
	$(BIN)/heli paper --out $(OUT)
	$(BIN)/heli analyze $(OUT)/bags/*/ --report $(OUT)/report
	$(BIN)/heli sweep --config config/realtime.yaml --scenarios 200 --seed 0 --rate 1000 --out $(SWEEP_OUT) --overwrite
	$(BIN)/heli paper --graph --config $(GRAPH_CONFIG) --rate $(GRAPH_RATE) --duration $(GRAPH_DURATION) --out $(OUT)/graph
	$(BIN)/heli run --realtime --rate 500 --duration 5 --bag $(OUT)/realtime --overwrite

# `make test`: every test but the node-graph ones (a few minutes); `make test-graph`: the tests
# that run the node graph, node processes talking over DDS (about ten minutes); `make check`:
# both, as CI runs them.  Two workers: this project's machines have two cores.
PYTEST := $(BIN)/python -m pytest -n 2 --dist worksteal --durations=25

test: $(STAMP)
	$(PYTEST) -m "not bench and not graph" test

test-graph: $(STAMP)
	$(PYTEST) -m "graph and not bench" test

check: test test-graph

# `colcon build` of the ament_python package (setup.cfg puts the console scripts in
# lib/heli_2dof, with the venv's python in their #! line), then, with install/setup.bash
# sourced (AMENT_PREFIX_PATH, PYTHONPATH), test/check_ament_index.py looks every executable
# up through ament_index_python and starts it.  CHECK_ARGS="--start recorder" narrows what
# is started.
colcon-check: $(STAMP)
	rm -rf $(COLCON_BASE)
	$(BIN)/colcon --log-base $(COLCON_BASE)/log build --base-paths . \
	  --build-base $(COLCON_BASE)/build --install-base $(COLCON_BASE)/install
	bash -ec 'source $(COLCON_BASE)/install/setup.bash; \
	  $(BIN)/python test/check_ament_index.py --prefix $(COLCON_BASE)/install/heli_2dof $(CHECK_ARGS)'

bench: $(STAMP)
	$(BIN)/python -m pytest -q -m bench test
	$(BIN)/python benchmarks/offline.py
	$(BIN)/python benchmarks/sweep.py --quick

clean:
	rm -rf $(VENV) out build install log *.egg-info
