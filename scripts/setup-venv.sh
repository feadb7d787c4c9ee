#!/usr/bin/env bash
# Idempotently create the project venv with the libtorch that tch 0.26 expects (torch==2.13.0).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${CVP_VENV:-$root/.venv}"
want_torch="2.13.0"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
have="$("$venv/bin/python" -c 'import torch; print(torch.__version__.split("+")[0])' 2>/dev/null || true)"
if [ "$have" != "$want_torch" ]; then
  "$venv/bin/pip" install -q --upgrade pip
  "$venv/bin/pip" install -q "torch==$want_torch" numpy pillow "grpcio==1.*" "grpcio-tools==1.*" "protobuf" 
fi
"$venv/bin/pip" install -q -r "$root/training/requirements.txt" 2>/dev/null || true
echo "venv ready: $venv (torch $("$venv/bin/python" -c 'import torch; print(torch.__version__)'))"
