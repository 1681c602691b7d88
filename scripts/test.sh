#!/usr/bin/env bash
# The README's test command: installs what the tests need when it can, builds the release
# binaries the system tests start, then runs every test of the workspace.
#
# What the tests need beyond the Rust toolchain: systemd-nspawn and systemd-analyze (the
# deployment tests), the DejaVu fonts (plots), cyclictest (the real-time benchmark's test),
# the local LLM venv (the bridge's end-to-end test) and iceoryx2's Python binding (the
# Python client's live test). When one is missing, this runs .ci/install-deps if it can
# (root with apt-get); otherwise it says what is missing and how to get it, and the tests
# that need it print SKIPPED.
set -euo pipefail
cd "$(dirname "$0")/.."

missing=()
command -v systemd-nspawn >/dev/null 2>&1 || missing+=("systemd-nspawn (Debian: systemd-container)")
command -v systemd-analyze >/dev/null 2>&1 || missing+=("systemd-analyze (Debian: systemd)")
command -v cyclictest >/dev/null 2>&1 || missing+=("cyclictest (Debian: rt-tests)")
[ -e /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] || missing+=("DejaVu fonts (Debian: fonts-dejavu-core)")
venv="${CORRA_LLM_VENV:-target/llm-venv}"
[ -x "$venv/bin/python" ] || missing+=("the local LLM venv $venv (scripts/local_llm/setup.sh)")
target/py-venv/bin/python -c "import iceoryx2" >/dev/null 2>&1 ||
  missing+=("the Python client's venv target/py-venv with iceoryx2==0.10.0 (.ci/install-deps)")

if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "scripts/test.sh: installing what the tests need (.ci/install-deps):"
    printf '  - %s\n' "${missing[@]}"
    .ci/install-deps
  else
    echo "scripts/test.sh: missing, the tests that need it will print SKIPPED:"
    printf '  - %s\n' "${missing[@]}"
    echo "  install with: sudo .ci/install-deps   (apt packages and the local LLM venv)"
  fi
fi

cargo build --release --workspace --bins
cargo test --workspace
