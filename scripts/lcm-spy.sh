#!/usr/bin/env bash
# Starts lcm-spy with the testbench's message types, so that every HIL_* channel is decoded.
# Debian's /usr/bin/lcm-spy cannot be used: it passes -Xincgc, which Java 17 rejects, and
# its class path lacks our types. Builds the types jar first if needed.
# Usage: scripts/lcm-spy.sh [--lcm-url URL] [other lcm-spy options]
#   default URL: udpm://239.255.76.67:7667?ttl=0 (LCM's default group, never leaves the host)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
url="udpm://239.255.76.67:7667?ttl=0"
args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --lcm-url) [ $# -ge 2 ] || { echo "lcm-spy.sh: --lcm-url needs a URL" >&2; exit 2; }; url="$2"; shift 2 ;;
    --lcm-url=*) url="${1#--lcm-url=}"; shift ;;
    -h|--help) sed -n '2,6p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) args+=("$1"); shift ;;
  esac
done

command -v java >/dev/null || { echo "lcm-spy.sh: java not found; run scripts/setup.sh" >&2; exit 1; }
types_jar="$(bash "$root/scripts/build-lcm-jar.sh")"
# jchart2d.jar pulls in jide-oss and xmlgraphics-commons through its manifest Class-Path;
# listing them here would make lcm-spy scan them for LCM types (noisy errors on Java 17).
cp="/usr/share/java/lcm.jar:/usr/share/java/jchart2d.jar:$types_jar"
for j in /usr/share/java/lcm.jar /usr/share/java/jchart2d.jar; do
  [ -f "$j" ] || { echo "lcm-spy.sh: $j not found; run scripts/setup.sh" >&2; exit 1; }
done
exec java -Djava.net.preferIPv4Stack=true -Xmx256m -ea -cp "$cp" lcm.spy.Spy --lcm-url="$url" "${args[@]}"
