#!/usr/bin/env bash
# Debian packages the tests need (the firmware is compiled for the UNO and run in simavr).
# Installs only what is missing; needs root (as on this project's machines and in CI).
set -euo pipefail
pkgs=(gcc-avr avr-libc arduino-core-avr arduino-mk simavr)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ]; then
  echo "missing Debian packages: ${missing[*]} (run: sudo apt-get install ${missing[*]})" >&2
  exit 0  # the firmware tests will say what is missing
fi
echo "installing ${missing[*]}" >&2
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null
apt-get install -y -qq "${missing[@]}" >/dev/null
