#!/usr/bin/env bash
# Builds the service image with podman, as the container tests use it.
#
#   bash tests/container/build.sh [IMAGE]        (default IMAGE: localhost/iik:test)
#
# 1. a base image (default localhost/iik-base:bookworm) made with debootstrap from Debian's
#    packages, since no container registry is reachable here; reused when it already exists;
# 2. a wheelhouse of the project and its dependencies in build/wheelhouse, built outside the
#    container with `pip wheel` by a Python of the base image's minor version, so the image
#    build needs no network;
# 3. the image, from the project's one Dockerfile with the BASE and WHEELS build arguments,
#    without network (everything comes from the wheelhouse) and in Docker format (an OCI image
#    would drop the HEALTHCHECK).
#
# Environment: IIK_BASE_IMAGE (base image name), IIK_WHEEL_PYTHON (interpreter that builds the
# wheelhouse, default python3), IIK_CONTAINER_CACHE (logs and scratch, default build/container),
# IIK_RUNC (default /usr/sbin/runc).
# Exits non-zero with a message on any failure. Users with Docker simply run `docker build .`.
set -euo pipefail

image="${1:-localhost/iik:test}"
root="$(cd "$(dirname "$0")/../.." && pwd)"
base="${IIK_BASE_IMAGE:-localhost/iik-base:bookworm}"
cache="${IIK_CONTAINER_CACHE:-$root/build/container}"
wheel_python="${IIK_WHEEL_PYTHON:-python3}"
started=$SECONDS
step_started=$SECONDS

say() { echo "container build: $*"; }
die() { echo "container build: error: $*" >&2; exit 1; }
lap() { lap="$(( SECONDS - step_started )) s"; step_started=$SECONDS; }   # sets $lap

command -v podman >/dev/null || die "podman is not installed (apt-get install -y podman runc debootstrap)"
source "$root/tests/container/podman-env.sh"
[ -x "$IIK_RUNC" ] || die "runc not found at $IIK_RUNC (apt-get install -y runc)"
mkdir -p "$cache"
pod info > "$cache/podman-info.log" 2>&1 \
  || { tail -n 5 "$cache/podman-info.log" >&2; die "podman does not work here; see $cache/podman-info.log"; }

mirror() {
  # The Debian mirror apt already uses on this machine (deb822 or one-line sources).
  local uri
  uri=$(grep -rhoE '^(URIs:|deb) +https?://[^ ]+/debian/?( |$)' /etc/apt/sources.list /etc/apt/sources.list.d/ 2>/dev/null \
        | grep -oE 'https?://[^ ]+' | head -n 1 || true)
  echo "${uri:-http://deb.debian.org/debian}"
}

# --- 1. the base image ---------------------------------------------------------------------------
if pod image exists "$base"; then
  say "base image $base exists, reused"
else
  command -v debootstrap >/dev/null || die "debootstrap is not installed (apt-get install -y debootstrap)"
  [ "$(id -u)" -eq 0 ] || die "making the base image with debootstrap needs root"
  source_mirror="$(mirror)"
  rootfs="$cache/rootfs"
  rm -rf "$rootfs"
  say "making base image $base with debootstrap from $source_mirror (about a minute)"
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$rootfs" "$source_mirror" \
    > "$cache/debootstrap.log" 2>&1 || { tail -n 5 "$cache/debootstrap.log" >&2; die "debootstrap failed; see $cache/debootstrap.log"; }
  # What `apt-get clean` and the slim images drop: downloaded packages and package lists (~95 MB).
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/cache/apt/*.bin "$rootfs"/var/lib/apt/lists/*
  tar -C "$rootfs" -cf "$cache/base.tar" . || die "could not pack the base root file system"
  pod import "$cache/base.tar" "$base" > "$cache/import.log" 2>&1 || die "podman import of the base image failed; see $cache/import.log"
  rm -rf "$rootfs" "$cache/base.tar"
  lap; say "base image $base made ($lap)"
fi
step_started=$SECONDS

# --- 2. the wheelhouse -----------------------------------------------------------------------------
# Compiled wheels (numpy, numba, ...) are for one Python minor version: the one in the image.
image_py=$(pod run --rm --network=host --entrypoint python3 "$base" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>"$cache/run.log") \
  || { grep -v systemd "$cache/run.log" | tail -n 5 >&2; die "could not run a container of $base (python3 in it); see $cache/run.log"; }
command -v "$wheel_python" >/dev/null || die "$wheel_python not found (set IIK_WHEEL_PYTHON to a Python $image_py)"
host_py=$("$wheel_python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
[ "$host_py" = "$image_py" ] \
  || die "$wheel_python is Python $host_py but the base image has Python $image_py; set IIK_WHEEL_PYTHON to a Python $image_py"
"$wheel_python" -m pip --version >/dev/null 2>&1 || die "$wheel_python has no pip"

wheels="$root/build/wheelhouse"
rm -rf "$wheels" "$root/build/lib" "$root/build/bdist."*   # no stale files from an earlier build
mkdir -p "$wheels"
say "building the wheelhouse in build/wheelhouse with Python $host_py"
# A fixed SOURCE_DATE_EPOCH makes the project's wheel byte-identical for identical sources, so an
# unchanged tree reuses podman's cached layers instead of reinstalling everything.
SOURCE_DATE_EPOCH=315532800 "$wheel_python" -m pip wheel --quiet "$root" -w "$wheels" > "$cache/wheel.log" 2>&1 \
  || { tail -n 20 "$cache/wheel.log" >&2; die "pip wheel failed; see $cache/wheel.log"; }
ls "$wheels"/iik-*.whl >/dev/null 2>&1 || die "pip wheel made no wheel of the project; see $cache/wheel.log"
lap; say "wheelhouse ready: $(ls "$wheels" | wc -l) wheels ($lap)"

# --- 3. the image ----------------------------------------------------------------------------------
old_id=$(pod image inspect "$image" --format '{{.Id}}' 2>/dev/null || true)
say "building $image from the Dockerfile (log: $cache/build.log)"
pod build --format docker --network=none --build-arg "BASE=$base" --build-arg WHEELS=build/wheelhouse \
  -t "$image" -f "$root/Dockerfile" "$root" > "$cache/build.log" 2>&1 \
  || { tail -n 30 "$cache/build.log" >&2; die "podman build failed; see $cache/build.log"; }
new_id=$(pod image inspect "$image" --format '{{.Id}}')
if [ -n "$old_id" ] && [ "$old_id" != "$new_id" ]; then
  pod rmi "$old_id" >/dev/null 2>&1 || true   # the previous build of this tag, unless a container uses it
fi
pod image inspect "$image" --format '{{json .Config.Healthcheck}}' | grep -q healthz \
  || die "$image has no HEALTHCHECK (was it built in OCI format?)"
cached=$(grep -c '^--> Using cache' "$cache/build.log" || true)
size=$(pod image inspect "$image" --format '{{.Size}}')
lap; say "built $image: $(( size / 1000000 )) MB, $cached cached step(s) ($lap)"
say "done in $(( SECONDS - started )) s"
