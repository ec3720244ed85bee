#!/usr/bin/env bash
# Regenerate requirements.lock: resolve pyproject's ranges (with the test extra) in a
# throw-away venv and record the exact versions. Commit the result.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
python3.11 -m venv "$tmp/venv"
"$tmp/venv/bin/pip" install -q --upgrade pip
"$tmp/venv/bin/pip" install -q ".[test]"
{
  echo "# Exact pins for pyproject.toml's ranges (with [test]). Regenerate: scripts/lock.sh"
  "$tmp/venv/bin/pip" freeze --exclude lvmcal
} > requirements.lock
rm -rf "$tmp"
