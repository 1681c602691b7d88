#!/usr/bin/env bash
# The README's test command: builds the release binaries the system tests start, then
# runs every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --workspace --bins
cargo test --workspace
