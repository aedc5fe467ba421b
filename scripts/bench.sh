#!/usr/bin/env bash
# Main job: runs the default bench scenario end to end. Installs what it needs on first use.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo run --release --locked -p hil-tests --bin bench -- "$@"
