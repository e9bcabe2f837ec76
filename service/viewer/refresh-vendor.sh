#!/usr/bin/env bash
# Refreshes the vendored three.js from the npm registry: the module build, the two add-ons the
# viewer imports, and the licence. Usage: service/viewer/refresh-vendor.sh [VERSION]
# (default: the pinned version below). Changing the version: edit THREE_VERSION, run this,
# reload /viewer and run tests/browser.
set -euo pipefail
THREE_VERSION="${1:-0.187.0}"
here="$(cd "$(dirname "$0")" && pwd)"
dest="$here/vendor/three"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

command -v npm >/dev/null || { echo "refresh-vendor.sh: npm is needed (apt-get install npm)" >&2; exit 1; }
(cd "$work" && npm pack --silent "three@$THREE_VERSION" >/dev/null)
tar -xzf "$work"/three-*.tgz -C "$work"
pkg="$work/package"

rm -rf "$dest"
mkdir -p "$dest/addons/controls" "$dest/addons/renderers"
# three.module.js imports three.core.js: both are needed.
cp "$pkg/build/three.module.js" "$pkg/build/three.core.js" "$pkg/LICENSE" "$dest/"
cp "$pkg/examples/jsm/controls/OrbitControls.js" "$dest/addons/controls/"
cp "$pkg/examples/jsm/renderers/CSS2DRenderer.js" "$dest/addons/renderers/"
echo "three@$THREE_VERSION from the npm registry (npm pack), files: build/three.module.js, build/three.core.js, examples/jsm/controls/OrbitControls.js, examples/jsm/renderers/CSS2DRenderer.js, LICENSE" > "$dest/VERSION"
echo "vendored three@$THREE_VERSION into $dest"
