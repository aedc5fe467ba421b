#!/usr/bin/env bash
# Builds target/lcm-java/hil_lcmtypes.jar: the lcm-gen -j classes of lcmtypes/lcm/*.lcm,
# compiled against Debian's lcm.jar, for lcm-spy and the Java cross-check.
# Rebuilds only when the .lcm files changed (checksum stamp); prints the jar's path.
# Usage: scripts/build-lcm-jar.sh [--force]
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
out="${LCM_JAVA_DIR:-$root/target/lcm-java}"
jar="$out/hil_lcmtypes.jar"
lcm_jar=/usr/share/java/lcm.jar

for tool in lcm-gen javac jar; do
  command -v "$tool" >/dev/null || { echo "build-lcm-jar: $tool not found; run scripts/setup.sh" >&2; exit 1; }
done
[ -f "$lcm_jar" ] || { echo "build-lcm-jar: $lcm_jar not found; run scripts/setup.sh" >&2; exit 1; }

shopt -s nullglob
lcm_files=("$root"/lcmtypes/lcm/*.lcm)
[ ${#lcm_files[@]} -gt 0 ] || { echo "build-lcm-jar: no .lcm files in $root/lcmtypes/lcm" >&2; exit 1; }

mkdir -p "$out"
stamp="$out/hil_lcmtypes.stamp"
want="$(cd "$root/lcmtypes/lcm" && sha256sum ./*.lcm)"
if [ "${1:-}" != "--force" ] && [ -f "$jar" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  echo "$jar"
  exit 0
fi

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
lcm-gen -j --jpath "$tmp/src" "${lcm_files[@]}" >/dev/null
mapfile -t sources < <(find "$tmp/src" -name '*.java' | sort)
javac -nowarn -encoding UTF-8 -cp "$lcm_jar" -d "$tmp/classes" "${sources[@]}"
jar cf "$tmp/hil_lcmtypes.jar" -C "$tmp/classes" .
# Rename into place, so that concurrent callers never see a half-written jar.
mv -f "$tmp/hil_lcmtypes.jar" "$jar.$$"
mv -f "$jar.$$" "$jar"
echo "$want" >"$stamp"
echo "$jar"
