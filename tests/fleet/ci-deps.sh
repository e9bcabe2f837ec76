#!/usr/bin/env bash
# The fleet tests run Debian's HAProxy in front of the replicas (deploy/fleet.sh). Installs it
# when missing; fails with a message when it cannot.
set -euo pipefail
if command -v haproxy >/dev/null; then
  echo "tests/fleet: $(haproxy -v | head -n 1)"
  exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
  echo "tests/fleet/ci-deps.sh: haproxy is missing and this is not root (apt-get install -y haproxy)" >&2
  exit 1
fi
echo "tests/fleet: installing haproxy with apt"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq || { echo "tests/fleet/ci-deps.sh: apt-get update failed" >&2; exit 1; }
apt-get install -y -qq haproxy >/dev/null || { echo "tests/fleet/ci-deps.sh: apt-get install -y haproxy failed" >&2; exit 1; }
command -v haproxy >/dev/null || { echo "tests/fleet/ci-deps.sh: haproxy still not found after installing it" >&2; exit 1; }
# Debian's package starts its own HAProxy where an init system runs; the fleet runs its own,
# on its own ports, so that one is neither needed nor in the way.
echo "tests/fleet: $(haproxy -v | head -n 1)"
