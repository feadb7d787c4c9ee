#!/usr/bin/env bash
# The rustc wrapper of scripts/fuzz.sh: compiles crates with libFuzzer's coverage instrumentation
# (SanitizerCoverage through stable -C flags, as cargo-fuzz passes them without a sanitizer), so
# no nightly toolchain is needed. As RUSTC_WORKSPACE_WRAPPER it sees only the workspace's crates;
# as RUSTC_WRAPPER (CVP_FUZZ_DEEP=1, with an explicit --target) every crate, and instruments the
# target's crates whose name matches CVP_SANCOV_CRATES (an extended regex). Build scripts, proc
# macros and what they use stay uninstrumented: they run on the host, without libFuzzer's
# callbacks. Cargo keeps the workspace's instrumented artifacts apart from the test build's (the
# workspace wrapper is part of their metadata).
rustc="$1"
shift
args=" $* "
crate=$(sed -nE 's/.* --crate-name ([A-Za-z0-9_]+) .*/\1/p' <<< "$args")
case "$args" in
  *" --crate-type proc-macro "* | *" -vV "*) exec "$rustc" "$@" ;;
esac
if [ -n "${CVP_SANCOV_CRATES:-}" ] && [[ "$args" != *" --target "* ]]; then
  exec "$rustc" "$@" # a host crate of the deep build
fi
if [ -z "$crate" ] || [[ "$crate" == build_script_* ]] || ! [[ "$crate" =~ ${CVP_SANCOV_CRATES:-.} ]]; then
  exec "$rustc" "$@"
fi
exec "$rustc" "$@" \
  -Cpasses=sancov-module \
  -Cllvm-args=-sanitizer-coverage-level=4 \
  -Cllvm-args=-sanitizer-coverage-inline-8bit-counters \
  -Cllvm-args=-sanitizer-coverage-pc-table \
  -Cllvm-args=-sanitizer-coverage-trace-compares
