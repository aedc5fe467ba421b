#!/usr/bin/env bash
# Idempotent system set-up for a fresh Debian 12 machine: installs the packages the
# build and the tests need, once. Safe to run again; it does nothing when all are present.
set -euo pipefail

PACKAGES=(
  # liblcm and its tools (lcm-gen, lcm-logger, lcm-logplayer, lcm-spy's jar)
  liblcm-dev liblcm-bin liblcm-java libjchart2d-java
  # bindgen needs libclang; javac builds the lcm-spy jar and the Java cross-check
  libclang-dev default-jdk-headless pkg-config
  # vcan: User-Mode Linux kernel with can/vcan modules, and the CAN/net tools
  user-mode-linux kmod can-utils iproute2
  # xvfb-run: the replay test starts lcm-spy headless
  xvfb xauth
)

# cantools (PyPI) decodes candump logs with the project's DBC in the vcan tests.
CANTOOLS_VERSION=45.1.0
ensure_cantools() {
  python3 -c "import cantools" 2>/dev/null && return 0
  echo "setup: installing cantools ${CANTOOLS_VERSION} from PyPI" >&2
  python3 -m pip install --quiet --disable-pip-version-check "cantools==${CANTOOLS_VERSION}" \
    || python3 -m pip install --quiet --break-system-packages "cantools==${CANTOOLS_VERSION}" \
    || echo "setup: cantools not installed; the DBC checks fall back to ids and lengths" >&2
}

missing=()
for p in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
  ensure_cantools
  exit 0
fi

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || { echo "setup: need root or sudo to install: ${missing[*]}" >&2; exit 1; }
  SUDO="sudo"
fi
echo "setup: installing ${missing[*]}" >&2
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
ensure_cantools
