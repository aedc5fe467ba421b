#!/usr/bin/env bash
# Runs every test of the workspace: formatting, lints, unit, property, cross-tool (C, Java,
# lcm-logger) and the vcan tests (natively, or inside a User-Mode Linux guest).
# Installs the system packages it needs on first use.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh

cargo fmt --all -- --check
cargo clippy --workspace --all-targets --locked -- -D warnings

log=$(mktemp)
trap 'rm -f "$log"' EXIT
set +e
cargo test --workspace --all-targets --locked --release --no-fail-fast 2>&1 | tee "$log"
status=${PIPESTATUS[0]}
# Doc tests (usage examples, and compile_fail proofs such as "lcm::Lcm is not Sync").
cargo test --workspace --doc --locked --release --no-fail-fast 2>&1 | tee -a "$log"
[ "${PIPESTATUS[0]}" -eq 0 ] || status=1
set -e
# One closing line for the whole run: the sum over every test binary.
awk '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i; if ($(i+1) ~ /^ignored/) s += $i } }
     END { printf "tests: %d passed, %d failed, %d skipped\n", p, f, s }' "$log"
exit "$status"
