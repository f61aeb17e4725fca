# Two set-up commands for a fresh machine: `make demo` and `make test`.
# Each creates .venv when missing and installs what it needs.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= out

.PHONY: install test demo lint bench clean

$(STAMP): setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[runtime,train,scale,dev]"
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy runtime firmware_bridge

test: lint
	$(VENV)/bin/pytest

demo: $(STAMP)
	$(VENV)/bin/auv-datagen --profile simulation --out $(OUT)/data/simulation.npz
	$(VENV)/bin/auv-datagen --profile field --out $(OUT)/data/field.npz
	$(VENV)/bin/auv-plot-dataset $(OUT)/data/simulation.npz --out-dir $(OUT)/plots/simulation
	$(VENV)/bin/auv-plot-dataset $(OUT)/data/field.npz --out-dir $(OUT)/plots/field
	@echo "demo: datasets in $(OUT)/data, plots in $(OUT)/plots"
	@echo "demo: training both PINN variants on a SHORT budget (one to three minutes each; see README for the full budget)"
	$(VENV)/bin/auv-train $(OUT)/data/simulation.npz --variant 6dof --short --out $(OUT)/models/pinn_6dof_short.pt
	$(VENV)/bin/auv-eval $(OUT)/models/pinn_6dof_short.pt $(OUT)/data/simulation.npz --out-dir $(OUT)/plots/pinn_6dof_short
	$(VENV)/bin/auv-train $(OUT)/data/field.npz --variant attitude --short --out $(OUT)/models/pinn_attitude_short.pt
	$(VENV)/bin/auv-eval $(OUT)/models/pinn_attitude_short.pt $(OUT)/data/field.npz --out-dir $(OUT)/plots/pinn_attitude_short
	@echo "demo: exporting both models to ONNX (dynamics + fused MPPI rollout-cost graph), verified against torch"
	$(VENV)/bin/auv-export $(OUT)/models/pinn_6dof_short.pt --dataset $(OUT)/data/simulation.npz --out-dir $(OUT)/models
	$(VENV)/bin/auv-export $(OUT)/models/pinn_attitude_short.pt --dataset $(OUT)/data/field.npz --out-dir $(OUT)/models
	@echo "demo: closed loop: auv-runtime (MPPI, K=1000, H=10, on each exported model) drives auv-board over a pty"
	$(VENV)/bin/auv-closed-loop $(OUT)/models/pinn_attitude_short.rollout.onnx --mission zigzag --duration 120 --out-dir $(OUT)/closed_loop
	$(VENV)/bin/auv-closed-loop $(OUT)/models/pinn_6dof_short.rollout.onnx --mission helix --duration 120 --out-dir $(OUT)/closed_loop_6dof
	$(MAKE) --no-print-directory flight FLIGHTS=3 FLIGHT_S=150 SEGMENT_S=60 TRAIN_ARGS="--epochs 30" CLOSED_LOOP_S=60

bench: $(STAMP)
	$(VENV)/bin/auv-bench-datagen
	$(VENV)/bin/auv-bench-link
	$(VENV)/bin/auv-bench-inference
	$(VENV)/bin/auv-bench-train

# the flight-log chain on the second vehicle (docs/flight_logs.md): sysid flights on the board -> auv-import ->
# auv-train --variant attitude -> auv-eval -> auv-export -> MPPI closed loop; settings in tools/flight_demo.sh
.PHONY: flight
flight: $(STAMP)
	VENV=$(VENV) OUT=$(OUT) bash tools/flight_demo.sh

clean:
	rm -rf $(OUT) .pytest_cache .ruff_cache .mypy_cache
