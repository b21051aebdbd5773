#!/usr/bin/env bash
# Install the Debian libraries the wheels need (open3d: libusb-1.0-0, libgomp1; opencv/open3d: libgl1),
# and the headless browser (with a font) in which the tests render the HTML reports.
set -euo pipefail
pkgs=(libusb-1.0-0 libgomp1 libgl1 chromium fonts-dejavu-core)
missing=()
for p in "${pkgs[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
sudo=""
[ "$(id -u)" -ne 0 ] && sudo="sudo"
echo "installing system packages: ${missing[*]}"
$sudo apt-get update -qq
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
