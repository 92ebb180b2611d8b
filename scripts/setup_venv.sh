#!/usr/bin/env bash
# Creates .venv at the repo root and installs everything avfleet needs, once.
# Set-up, not a product feature: what `make run` and `make test` call before the product exists.
# A stamp keyed on the content of the dependency files makes a second call a no-op.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv
PY=${PYTHON:-python3}

deps_hash() {
  # Every file whose change requires a reinstall.
  { cat requirements.txt pyproject.toml scripts/setup_venv.sh
    find msgs_schema -type f \( -name '*.msg' -o -name '*.srv' -o -name '*.txt' -o -name '*.xml' -o -name '*.toml' \) \
      -print0 | sort -z | xargs -0 cat
  } | sha256sum | cut -d' ' -f1
}

want=$(deps_hash)
stamp="$VENV/.avfleet-installed"
if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
  exit 0
fi

echo "setup: installing into $VENV (dependency hash ${want:0:12})"
[[ -x "$VENV/bin/python" ]] || "$PY" -m venv "$VENV"
# A venv created from another venv's python must not inherit the ROS wheels' bootstrap state.
unset LD_LIBRARY_PATH _ROS_WHEELS_BOOTSTRAP_COMPLETE
# --no-compile: compiling every installed module (torch's, ray's) costs a third of the install;
# Python compiles the ones a run imports, once, on first import.
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-compile -r requirements.txt
# av_msgs: the ROS 2 interface package, generated with rosidl and installed into the venv prefix.
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-build-isolation ./msgs_schema
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-build-isolation --no-deps -e .
echo "$want" > "$stamp"
echo "setup: done"
