#!/usr/bin/env bash
# Install the headless browser of the console's end-to-end tests (tests/e2e) when absent:
# Debian's chromium and chromium-driver (/usr/bin/chromium, /usr/bin/chromedriver).
# Needs root (or password-less sudo) and apt-get; otherwise it says why and exits 0, and
# the browser tests skip with that reason (kept in .venv/.browser-install.log).
set -uo pipefail
cd "$(dirname "$0")/.."
log=.venv/.browser-install.log
mkdir -p .venv
if command -v chromium >/dev/null && command -v chromedriver >/dev/null; then
  exit 0
fi
if [ "$(id -u)" = 0 ]; then as_root=(); elif sudo -n true 2>/dev/null; then as_root=(sudo -n);
else echo "cannot install chromium: not root and no password-less sudo" | tee "$log"; exit 0; fi
if ! command -v apt-get >/dev/null; then
  echo "cannot install chromium: no apt-get on this machine" | tee "$log"; exit 0
fi
echo "installing chromium and chromium-driver for the browser tests (apt-get) ..."
export DEBIAN_FRONTEND=noninteractive
if ! "${as_root[@]}" apt-get install -y -q chromium chromium-driver >"$log" 2>&1; then
  "${as_root[@]}" apt-get update -q >>"$log" 2>&1
  "${as_root[@]}" apt-get install -y -q chromium chromium-driver >>"$log" 2>&1 \
    || { echo "apt-get install chromium chromium-driver failed (see $log)"; exit 0; }
fi
echo "chromium installed" >>"$log"
