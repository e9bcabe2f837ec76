#!/usr/bin/env bash
# System packages the engine clients' tests need: Godot 3 headless (godot3-server) for the
# GDScript addon, Mono (mcs, mono, System.Net.Http) for the C# client. Installs only what is
# missing; fails with a message when it cannot.
set -euo pipefail
missing=()
command -v godot3-server >/dev/null || missing+=(godot3-server)
command -v mcs >/dev/null || missing+=(mono-mcs)
command -v mono >/dev/null || missing+=(mono-runtime)
# System.Net.Http.dll comes in its own package.
compgen -G "/usr/lib/mono/4.5/System.Net.Http.dll" >/dev/null || missing+=(libmono-system-net-http4.0-cil)
if [ "${#missing[@]}" -eq 0 ]; then
  echo "tests/clients: godot3-server and mono present"
  exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
  echo "tests/clients/ci-deps.sh: ${missing[*]} missing and not root to install them (apt-get install -y ${missing[*]})" >&2
  exit 1
fi
echo "tests/clients: installing ${missing[*]} with apt"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq || { echo "tests/clients/ci-deps.sh: apt-get update failed" >&2; exit 1; }
apt-get install -y -qq "${missing[@]}" >/dev/null || { echo "tests/clients/ci-deps.sh: apt-get install -y ${missing[*]} failed" >&2; exit 1; }
