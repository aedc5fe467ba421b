#!/bin/sh
# Decodes the sample candump log with cantools to show the DBC gives named signals.
# Needs `pip install cantools`. Usage: canopen/dbc/check.sh [candump.log]
set -eu
dir=$(dirname "$0")
log=${1:-$dir/sample.log}
out=$(python3 -m cantools decode --single-line "$dir/cia402_cst.dbc" < "$log")
printf '%s\n' "$out" | tail -n 8
for want in "TPDO1_Drive1(Statusword" "RPDO1_Drive2(Controlword" "Heartbeat_Drive3(NmtState: BootUp)" "NMT(Command: ResetNode"; do
    printf '%s\n' "$out" | grep -qF "$want" || { echo "missing: $want" >&2; exit 1; }
done
echo "cia402_cst.dbc: decoded $(printf '%s\n' "$out" | wc -l) frames with named signals"
