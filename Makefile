# Two commands set everything up on a fresh machine; both create and reuse .venv.
#   make run   - the main job
#   make test  - the full test suite
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup run test
setup:
	@scripts/setup_venv.sh

run: setup
	$(BIN)/avfleet doctor

test: setup
	$(BIN)/python -m pytest
