#!/usr/bin/env bash
# Idempotently create the project venv with the libtorch that tch 0.26 expects (torch==2.13.0,
# from PyPI) plus the Python toolkit's requirements. CVP_VENV overrides the location (.venv).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${CVP_VENV:-$root/.venv}"
source "$root/scripts/net.sh"
want_torch="2.13.0"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
have="$("$venv/bin/python" -c 'import torch; print(torch.__version__.split("+")[0])' 2>/dev/null || true)"
if [ "$have" != "$want_torch" ]; then
  pip_install "$venv/bin/pip" -q --upgrade pip
  pip_install "$venv/bin/pip" -q "torch==$want_torch"
fi
req="$root/training/requirements.txt"
stamp="$venv/.cvp-requirements.sha256"
if [ -f "$req" ] && ! sha256sum -c --status "$stamp" 2>/dev/null; then
  pip_install "$venv/bin/pip" -q -r "$req"
  sha256sum "$req" > "$stamp"
fi
echo "venv ready: $venv (torch $("$venv/bin/python" -c 'import torch; print(torch.__version__)'))"
