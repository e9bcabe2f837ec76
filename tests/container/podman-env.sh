# Sourced by the container scripts (tests/container/build.sh, .ci/run): how podman runs on
# these machines, with no Docker engine and no systemd. The Python helpers in iik_podman.py use the
# same settings.
#
#   runc as the runtime   crun fails here ("cgroups in hybrid mode not supported")
#   cgroupfs              there is no systemd to manage cgroups
#   no default ulimits    podman's defaults cannot be applied inside this kind of machine
#
# Defines `pod` (podman with those settings) and exports CONTAINERS_CONF.
IIK_RUNC="${IIK_RUNC:-/usr/sbin/runc}"
_iik_conf_dir="${IIK_CONTAINER_CACHE:-$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)/build/container}"
mkdir -p "$_iik_conf_dir"
# Written to a temporary file and renamed: another run may be reading it at the same time.
printf '[containers]\ndefault_ulimits = []\n[engine]\ncgroup_manager = "cgroupfs"\n' > "$_iik_conf_dir/containers.conf.$$"
mv -f "$_iik_conf_dir/containers.conf.$$" "$_iik_conf_dir/containers.conf"
export CONTAINERS_CONF="$_iik_conf_dir/containers.conf"
unset _iik_conf_dir
pod() { podman --runtime "$IIK_RUNC" "$@"; }
