#!/usr/bin/env bash
# Runs every test of the project on a fresh machine: installs Mesa's lavapipe (the Vulkan
# software adapter the WGSL tests run on) when absent and root, creates the worker's Python
# environment, then runs pytest and cargo test (after `cargo fmt --check`).
# TRIAGE_REQUIRE_GPU=1 (set by .ci/run) makes a missing GPU adapter a test failure.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

# formatting first (seconds): rustfmt.toml's style, where rustfmt is installed
if cargo fmt --version >/dev/null 2>&1; then
  echo "test: cargo fmt --check"
  cargo fmt --check || { echo "test: the Rust sources are not formatted: run 'cargo fmt'" >&2; exit 1; }
fi

if ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ]; then
    echo "test: installing mesa-vulkan-drivers (lavapipe)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers >/dev/null
  else
    echo "test: lavapipe is missing and this is not root: run 'sudo apt-get install mesa-vulkan-drivers'" >&2
  fi
fi
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"

bash python_env/setup.sh
echo "test: pytest (python_env)"
python_env/.venv/bin/python -m pytest -q python_env/tests

echo "test: cargo test"
cargo build --quiet --bins
echo "test: adapters wgpu finds:"
./target/debug/triage adapters
cargo test --all-targets
