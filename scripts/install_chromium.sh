#!/usr/bin/env bash
# Install headless Chromium (Debian package) for the report screenshot test
# (tests/test_report.py). Idempotent: does nothing when /usr/bin/chromium exists.
# Needs root (or sudo) and the Debian package archive.
set -euo pipefail
if [ -e /usr/bin/chromium ]; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  SUDO="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq chromium
/usr/bin/chromium --version
