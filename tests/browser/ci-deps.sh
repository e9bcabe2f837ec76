#!/usr/bin/env bash
# The browser tests drive Debian's Chromium (through Playwright's Python API, which downloads no
# browser of its own). Installs it when missing; fails with a message when it cannot.
set -euo pipefail
command -v chromium >/dev/null && exit 0
if [ "$(id -u)" -ne 0 ]; then
  echo "tests/browser/ci-deps.sh: chromium is missing and this is not root (apt-get install -y chromium)" >&2
  exit 1
fi
echo "installing chromium with apt"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq || { echo "tests/browser/ci-deps.sh: apt-get update failed" >&2; exit 1; }
apt-get install -y -qq chromium >/dev/null || { echo "tests/browser/ci-deps.sh: apt-get install -y chromium failed" >&2; exit 1; }
command -v chromium >/dev/null || { echo "tests/browser/ci-deps.sh: chromium still not found after installing it" >&2; exit 1; }
