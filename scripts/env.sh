# Source me: puts the project venv's torch (libtorch 2.13.0 for tch 0.26) on the build's path.
_cvp_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export CVP_VENV="${CVP_VENV:-$_cvp_root/.venv}"
export PATH="$CVP_VENV/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
export LIBTORCH_BYPASS_VERSION_CHECK="${LIBTORCH_BYPASS_VERSION_CHECK:-0}"
source "$_cvp_root/scripts/net.sh"
