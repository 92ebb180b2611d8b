# Two commands set everything up on a fresh machine; both create and reuse .venv.
#   make run   - the main job
#   make test  - the lint gate and the full test suite
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup run test
setup:
	@scripts/setup_venv.sh

# A full decentralised fleet episode on merge2 with the bundled trained policy, on random traffic
# (Poisson arrivals, what it was trained for); 30 slots, for the most AVs the episode puts on the road.
run: setup
	$(BIN)/avfleet run --scenario merge2 --set inflow_process=poisson --pool 30 --vs-idm --out runs/make-run

# The lint gate first (ruff, configured in pyproject.toml), then the suite in two pytest-xdist
# workers (most of its time is waiting on real processes, so two workers on two cores nearly halve it).
test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n 2 --dist loadgroup
