#!/usr/bin/env bash
# The README's main command: builds the release binaries and runs `corra demo` on the
# built-in traffic simulator with the default scenario (the paper's 3-lane, 5-obstacle
# case), ending with the summary and the path of the report (plots, metrics JSON).
# Extra arguments go to `corra demo` (e.g. --seconds 20, --scenario FILE, --out DIR).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --workspace --bins
out=(--out target/corra-demo)
for a in "$@"; do
  case "$a" in --out|--out=*) out=() ;; esac
done
exec "${CARGO_TARGET_DIR:-target}/release/corra" demo "${out[@]}" "$@"
