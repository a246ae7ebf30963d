#!/usr/bin/env bash
# Install what tests/browser needs: a headless Chromium (Debian's `chromium` package).
#
#   scripts/install_browser.sh        # as root (CI, this project's machines); idempotent
#
# Why a script of its own and not setup.sh: setup.sh needs only PyPI and no root;
# Chromium is a system package (apt, root, ~100 MB).  .ci/run calls this script, so
# CI always runs the browser test; on a machine without it, tests/browser is skipped
# with this script's name as the reason (under CI=true it fails instead).
# apt is retried: a mirror that hiccups once must not fail a CI run.
set -euo pipefail

say() { printf 'install_browser.sh: %s\n' "$*"; }

for name in chromium chromium-browser; do
  if command -v "$name" >/dev/null 2>&1; then
    say "found $(command -v "$name") ($("$name" --version 2>/dev/null | head -n 1))"
    exit 0
  fi
done

if [[ "$(id -u)" -ne 0 ]]; then
  say "error: Chromium is missing and installing it needs root: sudo apt-get install -y chromium"
  exit 1
fi

export DEBIAN_FRONTEND=noninteractive
for attempt in 1 2 3; do
  if apt-get update -qq && apt-get install -y -qq chromium >/dev/null; then
    say "installed $(chromium --version 2>/dev/null | head -n 1)"
    exit 0
  fi
  say "apt-get failed (attempt $attempt of 3)"
  sleep $((attempt * 10))
done
say "error: could not install Debian's chromium package"
exit 1
