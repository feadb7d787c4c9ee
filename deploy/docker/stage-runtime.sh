#!/usr/bin/env bash
# Stage what the runtime image needs, and verify that it loads.
#
#   stage-runtime.sh stage  SITE_PACKAGES BIN_DIR BUNDLE_DIR OUT_ROOT
#   stage-runtime.sh verify ROOT
#
# `stage` lays out, under OUT_ROOT:
#   opt/cvp/bin/{cvp-server,cvp-client}       release binaries
#   opt/cvp/lib/                               the wheel's torch/lib (libtorch, libc10, libgomp, ...)
#   opt/nvidia/<pkg>/lib/                      the wheel's nvidia/<pkg>/lib (CUDA 13 user-space libs)
#   opt/cvp/bundles/demo/                      the demo bundle
#   client/cvp-client                          the client binary alone (client image)
# The torch libraries carry RPATH $ORIGIN/../../nvidia/<pkg>/lib, which resolves from
# /opt/cvp/lib to /opt/nvidia/<pkg>/lib, so the layout works with or without LD_LIBRARY_PATH.
# Python-only and static pieces (libtorch_python, *.a, headers) and CUDA libraries libtorch never
# loads (cuFFTW, NVBLAS, cuSOLVERMg, NVPerf, checkpoint, alt NVRTC) are left out.
#
# `verify` checks that every binary and every library under ROOT/opt/cvp/lib resolves all its
# NEEDED entries (libcuda.so.1 excepted: the NVIDIA container runtime mounts the driver's), that
# cvp-server links libtorch_cuda (CVP_REQUIRE_TORCH_CUDA=0 turns that off) and that cvp-client
# does not link libtorch at all.
set -euo pipefail

die() { echo "stage-runtime: $*" >&2; exit 1; }

stage() {
  local site="$1" bin="$2" bundle="$3" out="$4"
  [ -d "$site/torch/lib" ] || die "no torch/lib under $site"
  [ -d "$site/nvidia" ] || die "no nvidia/ under $site (is torch the CUDA wheel?)"
  for b in cvp-server cvp-client; do [ -x "$bin/$b" ] || die "missing binary $bin/$b"; done
  [ -f "$bundle/bundle.toml" ] || die "no bundle.toml in $bundle"

  mkdir -p "$out/opt/cvp/bin" "$out/opt/cvp/lib" "$out/opt/nvidia" "$out/opt/cvp/bundles" "$out/client"
  install -m 0755 "$bin/cvp-server" "$bin/cvp-client" "$out/opt/cvp/bin/"
  install -m 0755 "$bin/cvp-client" "$out/client/cvp-client"

  local f name
  for f in "$site"/torch/lib/*.so*; do
    [ -f "$f" ] || continue
    name="$(basename "$f")"
    case "$name" in libtorch_python.so) continue ;; esac
    cp -a "$f" "$out/opt/cvp/lib/"
  done

  local d pkg
  for d in "$site"/nvidia/*/lib; do
    [ -d "$d" ] || continue
    pkg="$(basename "$(dirname "$d")")"
    mkdir -p "$out/opt/nvidia/$pkg/lib"
    for f in "$d"/*; do
      [ -f "$f" ] || continue
      name="$(basename "$f")"
      case "$name" in
        *.a|*.bc) continue ;;
        libcufftw.so*|libnvblas.so*|libcusolverMg.so*|libnvperf_*|libpcsamplingutil.so*|libcheckpoint.so*) continue ;;
        libnvrtc.alt.so*|libnvrtc-builtins.alt.so*) continue ;;
      esac
      cp -a "$f" "$out/opt/nvidia/$pkg/lib/"
    done
  done

  cp -a "$bundle" "$out/opt/cvp/bundles/demo"
  echo "staged: $(du -sh "$out/opt" | cut -f1) under $out/opt"
}

# The LD_LIBRARY_PATH the runtime image sets (kept in sync with the Dockerfile by check-deploy.sh).
lib_path() {
  local root="$1" p="$1/opt/cvp/lib" d
  for d in "$root"/opt/nvidia/*/lib; do [ -d "$d" ] && p="$p:$d"; done
  echo "$p"
}

verify() {
  local root="$1" bad=0 f missing
  local llp; llp="$(lib_path "$root")"
  local objs=("$root/opt/cvp/bin/cvp-server" "$root/opt/cvp/bin/cvp-client")
  for f in "$root"/opt/cvp/lib/*.so*; do [ -f "$f" ] && objs+=("$f"); done
  for f in "${objs[@]}"; do
    [ -e "$f" ] || { echo "verify: missing $f" >&2; bad=1; continue; }
    missing="$(LD_LIBRARY_PATH="$llp" ldd "$f" 2>&1 | grep 'not found' | grep -v 'libcuda\.so\.1' || true)"
    if [ -n "$missing" ]; then echo "verify: $f has unresolved libraries:" >&2; echo "$missing" >&2; bad=1; fi
  done
  # Without LD_LIBRARY_PATH the rpaths alone should do (the binaries need RPATH $ORIGIN/../lib).
  missing="$(env -u LD_LIBRARY_PATH ldd "$root/opt/cvp/bin/cvp-server" 2>&1 | grep 'not found' | grep -v 'libcuda\.so\.1' || true)"
  [ -z "$missing" ] || echo "verify: note: cvp-server needs LD_LIBRARY_PATH (no RPATH \$ORIGIN/../lib): $missing" >&2
  if ! command -v readelf >/dev/null 2>&1; then
    echo "verify: no readelf here (binutils); NEEDED checks skipped (the builder stage ran them)"
  elif [ "${CVP_REQUIRE_TORCH_CUDA:-1}" = 1 ]; then
    if ! readelf -d "$root/opt/cvp/bin/cvp-server" | grep -q 'NEEDED.*\[libtorch_cuda\.so\]'; then
      echo "verify: cvp-server does not link libtorch_cuda.so (link with -Wl,--no-as-needed -ltorch_cuda, or set CVP_REQUIRE_TORCH_CUDA=0)" >&2
      bad=1
    fi
  fi
  if command -v readelf >/dev/null 2>&1 && readelf -d "$root/opt/cvp/bin/cvp-client" | grep -qE 'NEEDED.*\[lib(torch|c10)'; then
    echo "verify: cvp-client links libtorch; the client image must not need it" >&2
    bad=1
  fi
  [ "$bad" = 0 ] || die "verification failed"
  echo "verified: binaries and libraries under $root/opt resolve (LD_LIBRARY_PATH=$llp)"
}

case "${1:-}" in
  stage) [ $# -eq 5 ] || die "usage: $0 stage SITE_PACKAGES BIN_DIR BUNDLE_DIR OUT_ROOT"; shift; stage "$@" ;;
  verify) [ $# -eq 2 ] || die "usage: $0 verify ROOT"; verify "$2" ;;
  lib-path) [ $# -eq 2 ] || die "usage: $0 lib-path ROOT"; lib_path "$2" ;;
  *) die "usage: $0 {stage|verify|lib-path} ..." ;;
esac
