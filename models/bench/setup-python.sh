#!/usr/bin/env bash
# Python's onnxruntime for `skylane bench model`'s reference runs: a venv under the model store
# ($SKYLANE_HOME, default ~/.skylane) with the same onnxruntime wheel whose libonnxruntime.so
# skylane loads (models/setup-weights.sh downloaded it). The bench finds $STORE/venv by itself;
# without it, it runs without the Python figures and says so. Idempotent.
set -euo pipefail

STORE="${SKYLANE_HOME:-$HOME/.skylane}"
PY="${PYTHON:-python3}"
WHL="$(ls "$STORE"/downloads/onnxruntime-1.32.0-*.whl 2>/dev/null | head -n 1 || true)"
if [[ -z "$WHL" ]]; then
  echo "no onnxruntime 1.32.0 wheel in $STORE/downloads: run models/setup-weights.sh first" >&2
  exit 1
fi
if [[ ! -x "$STORE/venv/bin/python3" ]]; then
  "$PY" -m venv "$STORE/venv"
fi
"$STORE/venv/bin/python3" -m pip install --quiet "$WHL"
"$STORE/venv/bin/python3" -c "import onnxruntime, numpy; print('onnxruntime', onnxruntime.__version__, 'numpy', numpy.__version__, 'in $STORE/venv')"
