#!/usr/bin/env bash
# Reproduce the shipped demo bundle (bundles/demo) and the example images (examples/) from scratch.
#   training/build_bundle.sh            # full bundle (~18 min, 1 thread; CVP_TRAIN_THREADS=2 for 2)
#   training/build_bundle.sh --smoke    # CI smoke: tiny data, a few steps, bundle in a temp dir
# Extra arguments go to `python -m cvp_train.build_bundle`.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
py="${CVP_PYTHON:-$root/.venv/bin/python}"
cd "$here"
if [ "${1:-}" = "--smoke" ]; then
  shift
  exec "$py" -m cvp_train.build_bundle --smoke --threads 1 "$@"
fi
exec "$py" -m cvp_train.build_bundle --threads "${CVP_TRAIN_THREADS:-1}" --out "$root/bundles/demo" --examples "$root/examples" "$@"
