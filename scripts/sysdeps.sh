#!/usr/bin/env bash
# System packages PROSE needs (Debian names). Installs them with apt when run as root,
# otherwise prints the exact packages to install and fails.
set -euo pipefail

# package  : how to tell it is present
need=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need+=(libusb-1.0-0)   # open3d links it
ldconfig -p 2>/dev/null | grep -q 'libgomp.so.1' || need+=(libgomp1)          # open3d / scipy OpenMP
python3 -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null || need+=(python3)
python3 -c 'import venv, ensurepip' 2>/dev/null || need+=(python3-venv)
command -v redis-server >/dev/null 2>&1 || need+=(redis-server)              # the service and its tests
# The page tests (HTML report, /docs) in headless Chromium, driven by selenium through chromedriver.
command -v chromium >/dev/null 2>&1 || need+=(chromium)
command -v chromedriver >/dev/null 2>&1 || need+=(chromium-driver)

if [ ${#need[@]} -eq 0 ]; then
  exit 0
fi
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing system packages: ${need[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
else
  echo "missing system packages: ${need[*]}" >&2
  echo "install them with: sudo apt-get install ${need[*]}" >&2
  exit 1
fi
