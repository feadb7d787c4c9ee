#!/usr/bin/env bash
# Builds the workspace against the project venv's libtorch. `--release` for release binaries.
# Used by the README, CI (.ci/run via scripts/test.sh) and the Dockerfile: one source of truth.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup-venv.sh >/dev/null
source scripts/env.sh
profile=()
[ "${1:-}" = "--release" ] && profile=(--release)
cargo build --workspace --bins "${profile[@]}"
