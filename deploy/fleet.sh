#!/usr/bin/env bash
# A local fleet of the pose service: N `iik serve` replicas, each on its own loopback port,
# behind HAProxy running deploy/haproxy.cfg. Rigs are told only HAProxy's address.
#
#   deploy/fleet.sh up N       N replicas behind HAProxy on 127.0.0.1:${IIK_FLEET_PORT:-8080};
#                              returns once every replica is ready and in HAProxy's rotation. On a
#                              fleet of N whose HAProxy has died, starts HAProxy again
#   deploy/fleet.sh status     one line per replica: INDEX PORT PID STATE (ready | draining | down);
#                              exits 1, saying so, when replicas run and HAProxy does not
#   deploy/fleet.sh kill I     SIGKILL replica I (a crash); it stays down
#   deploy/fleet.sh restart I  SIGTERM replica I, wait for its exit, start it again, wait until ready
#   deploy/fleet.sh reload     every replica reloads its models and API keys in place (SIGHUP);
#                              returns once each has, one line per replica saying what changed
#   deploy/fleet.sh down       stop everything it started (idempotent)
#
# Replicas are numbered from 1; replica I listens on IIK_FLEET_BASE_PORT + I - 1. `restart`
# first puts the replica in HAProxy's drain state (no new connections), as a Kubernetes Service
# stops routing to a pod it terminates.
#
# Environment:
#   IIK_FLEET_PORT           HAProxy's port on 127.0.0.1 (default 8080)
#   IIK_FLEET_BASE_PORT      replica 1's port (default IIK_FLEET_PORT + 1)
#   IIK_FLEET_DIR            the run directory (default build/fleet in the project): the state of
#                            the fleet (fleet.env, replica-I.pid, haproxy.pid), the logs
#                            (replica-I.log, haproxy.log), the rendered haproxy.cfg and
#                            HAProxy's admin socket haproxy.sock
#   IIK_FLEET_IIK            the iik command (default .venv/bin/iik in the project, else iik on PATH)
#   IIK_FLEET_HAPROXY        the haproxy command (default haproxy)
#   IIK_FLEET_PYTHON         a Python 3 for the probes (default .venv/bin/python in the project,
#                            else python3)
#   IIK_FLEET_READY_TIMEOUT  seconds a replica may take to become ready (default 300: a first
#                            start compiles the numerical kernels)
#   IIK_FLEET_STOP_TIMEOUT   seconds a replica may take to exit after SIGTERM before it is
#                            killed (default 30)
#   IIK_FLEET_RELOAD_TIMEOUT seconds a replica may take to reload (default 60)
#   IIK_* settings of `iik serve` (IIK_MODELS_DIR, IIK_LOG_LEVEL, ...) reach every replica.
#
# "Ready" means what HAProxy and a rig need: the replica's /readyz is 200 with nothing left
# warming (tracked and refined requests would otherwise wait for the compiler), and HAProxy's
# health checks have put it in rotation.
set -euo pipefail

prog="deploy/fleet.sh"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
run_dir="${IIK_FLEET_DIR:-$root/build/fleet}"
template="$root/deploy/haproxy.cfg"
haproxy_bin="${IIK_FLEET_HAPROXY:-haproxy}"
ready_timeout="${IIK_FLEET_READY_TIMEOUT:-300}"
stop_timeout="${IIK_FLEET_STOP_TIMEOUT:-30}"
reload_timeout="${IIK_FLEET_RELOAD_TIMEOUT:-60}"
max_replicas=64

die() { echo "$prog: error: $*" >&2; exit 1; }
say() { echo "$prog: $*"; }
warn() { echo "$prog: warning: $*" >&2; }
usage() {
  echo "usage:" >&2
  sed -n '5,12p' "${BASH_SOURCE[0]}" | sed 's/^#//' >&2
  exit 2
}

# A whole number of at most 9 digits, read as decimal whatever its leading zeros: bash's
# arithmetic reads 010 as octal (8) and fails on 08, so every number is passed through
# decimal() before any arithmetic.
is_uint() { [[ "$1" =~ ^[0-9]{1,9}$ ]]; }
decimal() { echo $(( 10#$1 )); }
for name in IIK_FLEET_READY_TIMEOUT IIK_FLEET_STOP_TIMEOUT IIK_FLEET_RELOAD_TIMEOUT IIK_FLEET_PORT IIK_FLEET_BASE_PORT; do
  value="${!name-}"
  [ -z "$value" ] || is_uint "$value" || die "$name must be a whole number, got '$value'"
  [ -z "$value" ] || printf -v "$name" '%s' "$(decimal "$value")"
done
ready_timeout="$(decimal "${IIK_FLEET_READY_TIMEOUT:-300}")"
stop_timeout="$(decimal "${IIK_FLEET_STOP_TIMEOUT:-30}")"
reload_timeout="$(decimal "${IIK_FLEET_RELOAD_TIMEOUT:-60}")"

iik_command() {
  if [ -n "${IIK_FLEET_IIK:-}" ]; then
    command -v "$IIK_FLEET_IIK" >/dev/null || die "IIK_FLEET_IIK=$IIK_FLEET_IIK is not a command"
    command -v "$IIK_FLEET_IIK"
  elif [ -x "$root/.venv/bin/iik" ]; then
    echo "$root/.venv/bin/iik"
  elif command -v iik >/dev/null; then
    command -v iik
  else
    die "no iik command: not in $root/.venv/bin nor on PATH (install the project, or set IIK_FLEET_IIK)"
  fi
}

python_command() {
  if [ -n "${IIK_FLEET_PYTHON:-}" ]; then
    echo "$IIK_FLEET_PYTHON"
  elif [ -x "$root/.venv/bin/python" ]; then
    echo "$root/.venv/bin/python"
  else
    command -v python3 || die "no python3 found (set IIK_FLEET_PYTHON)"
  fi
}
python="$(python_command)"

# Small probes in Python (the project needs it anyway; no socat or curl required):
#   free PORT...   exit 1 naming the first port of 127.0.0.1 that cannot be bound
#   probe PORT...  one word per port: ready, warming, unready (503 or another status), refused
#                  (nothing listens, or the connection failed), timeout (no answer within 2 s)
#   servers SOCK   "NAME STATUS" for each server of backend iik, from HAProxy's `show stat`
#   admin SOCK CMD one runtime API command; fails when HAProxy answers with an error
# shellcheck disable=SC2016
probes_py='
import json, socket, sys, urllib.error, urllib.request

def ask(path, command):
    with socket.socket(socket.AF_UNIX) as sock:
        sock.settimeout(5)
        sock.connect(path)
        sock.sendall(command.encode() + b"\n")
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks).decode()

what, args = sys.argv[1], sys.argv[2:]
if what == "free":
    for port in args:
        with socket.socket() as sock:
            # As iik serve and HAProxy bind: a port held only by closed connections
            # (TIME_WAIT) is free for them.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(("127.0.0.1", int(port)))
            except OSError as err:
                print(f"{port} {err.strerror or err}")
                sys.exit(1)
elif what == "probe":
    for port in args:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2) as answer:
                body = json.loads(answer.read() or b"{}")
            print("warming" if body.get("warming") else "ready")
        except urllib.error.HTTPError:
            print("unready")
        except TimeoutError:
            print("timeout")
        except urllib.error.URLError as err:
            print("timeout" if isinstance(err.reason, TimeoutError) else "refused")
        except (OSError, ValueError):
            print("refused")
elif what == "servers":
    try:
        text = ask(args[0], "show stat")
    except OSError:
        sys.exit(1)
    lines = text.splitlines()
    header = lines[0].lstrip("# ").split(",") if lines else []
    if "svname" not in header:
        sys.exit(1)
    for line in lines[1:]:
        row = dict(zip(header, line.split(",")))
        if row.get("pxname") == "iik" and row.get("svname") not in ("FRONTEND", "BACKEND"):
            print(row["svname"], row["status"].replace(" ", "_"))
elif what == "admin":
    answer = ask(args[0], args[1]).strip()
    if answer:
        print(answer, file=sys.stderr)
        sys.exit(1)
'
py() { "$python" -c "$probes_py" "$@"; }

# --- the run directory ----------------------------------------------------------------------------
fleet_env="$run_dir/fleet.env"
sock="$run_dir/haproxy.sock"
pid_file() { echo "$run_dir/replica-$1.pid"; }
log_file() { echo "$run_dir/replica-$1.log"; }
# Markers: replica-I.draining while `restart` stops it; replica-I.served once it has been ready.
marker() { echo "$run_dir/replica-$1.$2"; }

# fleet.env is read as data, never run as shell: only the lines replicas=, base_port= and
# lb_port= with a number are taken; any other line makes it damaged.
load_fleet() {
  [ -f "$fleet_env" ] || die "no fleet in $run_dir ($prog up N starts one; IIK_FLEET_DIR names another run directory)"
  local line key value damaged=""
  replicas="" base_port="" lb_port=""
  while IFS= read -r line || [ -n "$line" ]; do
    key="${line%%=*}" value="${line#*=}"
    if [[ "$line" == *=* ]] && is_uint "$value" && [[ "$key" =~ ^(replicas|base_port|lb_port)$ ]]; then
      printf -v "$key" '%s' "$(decimal "$value")"
    else
      damaged=1
    fi
  done < "$fleet_env"
  [ -z "$damaged" ] && [ -n "$replicas" ] && [ -n "$base_port" ] && [ -n "$lb_port" ] \
    || die "$fleet_env is damaged (expected replicas=, base_port=, lb_port=); $prog down, then up again"
}

replica_port() { echo $(( base_port + $1 - 1 )); }

check_index() {
  is_uint "$1" && [ "$(decimal "$1")" -ge 1 ] && [ "$(decimal "$1")" -le "$replicas" ] \
    || die "no replica '$1': the fleet in $run_dir has replicas 1 to $replicas"
}

# The process behind a pid file, if it is still the one we started (pids are reused): its
# command line must be ours. A zombie has an empty command line and counts as gone.
cmdline() { { tr '\0' ' ' < "/proc/$1/cmdline"; } 2>/dev/null || true; }
is_replica() { [[ "$(cmdline "$1")" == *" serve "*"--port $(replica_port "$2") "* ]] \
               && [ "$(readlink "/proc/$1/cwd" 2>/dev/null)" = "$run_dir" ]; }
is_haproxy() { [[ "$(cmdline "$1")" == *"-f $run_dir/haproxy.cfg"* ]]; }
# With its pid file lost (deleted, or the run directory cleaned), a live process would be
# orphaned: running, holding its port, invisible to status and down. So it is looked for
# among the live processes (a replica runs in the run directory on its port; HAProxy on the
# run directory's configuration), and its pid file written again.
#   find_pid TEST PIDFILE WORD [ARG]: the pid in PIDFILE if TEST PID [ARG] holds, else the first
#   live process with WORD as one of its arguments for which it holds.
find_pid() {
  local test="$1" file="$2" word="$3" arg="${4-}" pid entry
  if [ -f "$file" ]; then
    pid="$(cat "$file")"
    if is_uint "$pid" && "$test" "$pid" $arg; then echo "$pid"; return 0; fi
  fi
  for entry in $(grep -lzxF -- "$word" /proc/[0-9]*/cmdline 2>/dev/null); do
    pid="${entry#/proc/}" pid="${pid%/cmdline}"
    if "$test" "$pid" $arg; then
      echo "$pid" > "$file" 2>/dev/null || true
      echo "$pid"
      return 0
    fi
  done
  return 1
}
replica_pid() { find_pid is_replica "$(pid_file "$1")" "$(replica_port "$1")" "$1"; }
haproxy_pid() { find_pid is_haproxy "$run_dir/haproxy.pid" "$run_dir/haproxy.cfg"; }

# HAProxy's view of replica I: UP, DOWN, DRAIN, MAINT, UP_1/2 (going down), DOWN_1/2 (coming
# up), ...; empty when HAProxy does not answer.
haproxy_status() {
  py servers "$sock" 2>/dev/null | awk -v name="iik$1" '$1 == name { print $2 }' || true
}

# --- starting and waiting -------------------------------------------------------------------------
start_replica() {
  local i="$1" port log
  port="$(replica_port "$i")"
  log="$(log_file "$i")"
  rm -f "$(marker "$i" served)" "$(marker "$i" draining)"
  echo "--- $prog: replica $i starting on 127.0.0.1:$port at $(date -u +%FT%TZ)" >> "$log"
  # setsid: its own session, so a signal to the caller's terminal or process group (Ctrl-C,
  # a test runner stopping its children) does not reach it; only `down` stops it. Every
  # descriptor is redirected (and the lock's closed) so that nothing waits on this script's.
  # IIK_FORWARDED_ALLOW_IPS: HAProxy connects from 127.0.0.1, and only its X-Forwarded-For
  # (it drops the client's own) names the rig whose limits a request counts against.
  ( cd "$run_dir" && IIK_FORWARDED_ALLOW_IPS=127.0.0.1 exec setsid "$iik" serve --host 127.0.0.1 --port "$port" \
      --workers 1 </dev/null >>"$log" 2>&1 9>&- ) &
  echo "$!" > "$(pid_file "$i")"
}

# Waits until every replica named is ready (see the header) and in rotation.
wait_ready() {
  local deadline=$(( SECONDS + ready_timeout )) pending=("$@") still i pid states status port
  while [ "${#pending[@]}" -gt 0 ]; do
    still=()
    local ports=()
    for i in "${pending[@]}"; do ports+=("$(replica_port "$i")"); done
    mapfile -t states < <(py probe "${ports[@]}")
    local k=0
    for i in "${pending[@]}"; do
      port="$(replica_port "$i")"
      if ! pid="$(replica_pid "$i")"; then
        echo "$prog: error: replica $i (port $port) exited before it was ready; the end of its log, $(log_file "$i"):" >&2
        tail -n 15 "$(log_file "$i")" | sed 's/^/    /' >&2
        return 1
      fi
      if [ "${states[$k]:-}" = ready ]; then
        status="$(haproxy_status "$i")"
        if [ "$status" = DRAIN ] || [[ "$status" == MAINT* ]]; then
          py admin "$sock" "set server iik/iik$i state ready" || { echo "$prog: error: HAProxy refused to put iik$i back in rotation" >&2; return 1; }
          still+=("$i")
        elif [ "$status" = UP ] || { [ -z "$status" ] && ! haproxy_pid >/dev/null; }; then
          touch "$(marker "$i" served)"  # in rotation (or no HAProxy to wait for: restart warned)
        else
          still+=("$i")  # HAProxy's checks have not passed twice yet
        fi
      else
        still+=("$i")
      fi
      k=$(( k + 1 ))
    done
    pending=("${still[@]+"${still[@]}"}")
    [ "${#pending[@]}" -eq 0 ] && return 0
    if [ "$SECONDS" -ge "$deadline" ]; then
      for i in "${pending[@]}"; do
        echo "$prog: error: replica $i (port $(replica_port "$i"), pid $(replica_pid "$i" || echo -)) was not ready after ${ready_timeout} s (its /readyz: $(py probe "$(replica_port "$i")"), HAProxy: $(haproxy_status "$i" || true)); the end of its log, $(log_file "$i"):" >&2
        tail -n 15 "$(log_file "$i")" | sed 's/^/    /' >&2
      done
      return 1
    fi
    sleep 0.2
  done
}

# Whether process $1 still exists and has not died yet (a zombie has: it only waits for
# its parent to read its status). Its command line is no test here: an exiting process
# loses it before it is dead.
running() {
  local stat
  { read -r stat < "/proc/$1/stat"; } 2>/dev/null || return 1
  stat="${stat##*) }"
  [[ "${stat%% *}" != [ZX] ]]
}

# Waits up to $2 seconds for process $1 (not our child) to be gone.
wait_gone() {
  local pid="$1" deadline=$(( SECONDS + $2 ))
  while running "$pid"; do
    [ "$SECONDS" -ge "$deadline" ] && return 1
    sleep 0.05
  done
}

render_config() {
  # The template's server lines in backend iik are replaced by one per replica; nothing else
  # in it changes. Bind address and socket path come from the environment (see the file).
  local servers="" i
  for (( i = 1; i <= replicas; i++ )); do
    servers+="    server iik$i 127.0.0.1:$(replica_port "$i")"$'\n'
  done
  SERVERS="$servers" awk '
    /^[^ \t#]/ { in_backend = ($1 == "backend" && $2 == "iik") }
    in_backend && /^[ \t]*server[ \t]/ { if (!done) printf "%s", ENVIRON["SERVERS"]; done = 1; next }
    { print }
    END { if (!done) exit 3 }
  ' "$template" > "$run_dir/haproxy.cfg" \
    || die "$template has no server line in its 'backend iik' section to replace"
}

lock() {
  mkdir -p "$run_dir" || die "cannot create the run directory $run_dir"
  exec 9>"$run_dir/lock"
  flock -w 600 9 || die "another $prog command has held $run_dir/lock for 10 minutes"
}

# HAProxy on the run directory's configuration, until its admin socket answers; false (its log
# shown) when it exits or does not answer within 10 s. The log is appended to, so that a
# restart keeps what the HAProxy before it said.
start_haproxy() {
  export IIK_LB_BIND="127.0.0.1:$lb_port" IIK_LB_STATS_SOCKET="$sock"
  ( exec setsid "$haproxy_bin" -f "$run_dir/haproxy.cfg" </dev/null >>"$run_dir/haproxy.log" 2>&1 9>&- ) &
  echo "$!" > "$run_dir/haproxy.pid"
  local deadline=$(( SECONDS + 10 ))
  until py servers "$sock" >/dev/null 2>&1; do
    if ! haproxy_pid >/dev/null; then
      echo "$prog: error: HAProxy exited at start; its log, $run_dir/haproxy.log:" >&2
      sed 's/^/    /' "$run_dir/haproxy.log" >&2
      return 1
    fi
    if [ "$SECONDS" -ge "$deadline" ]; then
      echo "$prog: error: HAProxy's admin socket $sock did not answer within 10 s (log: $run_dir/haproxy.log)" >&2
      return 1
    fi
    sleep 0.1
  done
}

# --- commands -------------------------------------------------------------------------------------
cmd_up() {
  [ "$#" -eq 1 ] || usage
  local n="$1" i ports=() line started
  is_uint "$n" && [ "$(decimal "$n")" -ge 1 ] && [ "$(decimal "$n")" -le "$max_replicas" ] \
    || die "N must be a number of replicas from 1 to $max_replicas, got '$n'"
  n="$(decimal "$n")"
  command -v "$haproxy_bin" >/dev/null \
    || die "haproxy not found (Debian: apt-get install -y haproxy; or set IIK_FLEET_HAPROXY to its path)"
  iik="$(iik_command)"
  [ -f "$template" ] || die "the HAProxy configuration $template is missing"
  lock
  if [ -f "$fleet_env" ]; then
    local alive
    alive="$(load_fleet
             count=0
             for (( i = 1; i <= replicas; i++ )); do replica_pid "$i" >/dev/null && count=$(( count + 1 )); done
             haproxy_pid >/dev/null && count=$(( count + 1000 ))
             echo "$count $replicas")"
    if [ "${alive% *}" -ge 1000 ] || { [ "${alive% *}" -gt 0 ] && [ "${alive#* }" != "$n" ]; }; then
      die "a fleet is already running from $run_dir ($prog status shows it, $prog down stops it)"
    fi
    if [ "${alive% *}" -gt 0 ]; then  # replicas up and HAProxy gone: bring HAProxy back
      restart_haproxy
      return
    fi
  fi
  lb_port="${IIK_FLEET_PORT:-8080}"
  base_port="${IIK_FLEET_BASE_PORT:-$(( lb_port + 1 ))}"
  replicas="$n"
  [ "$lb_port" -ge 1 ] && [ "$lb_port" -le 65535 ] || die "IIK_FLEET_PORT=$lb_port is not a TCP port"
  [ "$base_port" -ge 1 ] && [ $(( base_port + n - 1 )) -le 65535 ] \
    || die "IIK_FLEET_BASE_PORT=$base_port: replica ports $base_port to $(( base_port + n - 1 )) are not all TCP ports"
  if [ "$lb_port" -ge "$base_port" ] && [ "$lb_port" -le $(( base_port + n - 1 )) ]; then
    die "IIK_FLEET_PORT=$lb_port is one of the replicas' ports ($base_port to $(( base_port + n - 1 )), from IIK_FLEET_BASE_PORT)"
  fi
  if ! line="$(py free "$lb_port")"; then
    die "port $lb_port on 127.0.0.1 (HAProxy's, IIK_FLEET_PORT) is taken: ${line#* }"
  fi
  for (( i = 1; i <= n; i++ )); do ports+=("$(replica_port "$i")"); done
  if ! line="$(py free "${ports[@]}")"; then
    die "port ${line%% *} on 127.0.0.1 (replica $(( ${line%% *} - base_port + 1 )); replicas use $base_port to $(( base_port + n - 1 )), IIK_FLEET_BASE_PORT) is taken: ${line#* }"
  fi

  rm -f "$run_dir"/replica-*.pid "$run_dir"/replica-*.log "$run_dir"/replica-*.draining "$run_dir"/replica-*.served \
        "$run_dir/haproxy.pid" "$run_dir/haproxy.log" "$sock"
  printf 'replicas=%s\nbase_port=%s\nlb_port=%s\n' "$n" "$base_port" "$lb_port" > "$fleet_env"
  render_config
  export IIK_LB_BIND="127.0.0.1:$lb_port" IIK_LB_STATS_SOCKET="$sock"
  if ! line="$("$haproxy_bin" -c -q -f "$run_dir/haproxy.cfg" 2>&1)"; then
    die "HAProxy refuses the configuration $run_dir/haproxy.cfg (made from $template): $line"
  fi
  started=$SECONDS

  # Whatever fails from here on stops what was started; the logs stay.
  trap 'echo "$prog: stopping what was started (logs stay in $run_dir)" >&2; stop_all >/dev/null 2>&1 || true' ERR
  start_haproxy

  # Replica 1 first, the others once it is warm: a first start compiles the numerical
  # kernels into numba's cache (half a minute of CPU), and the later replicas then read them
  # from it instead of each compiling the same kernels at the same time. On a filled cache
  # this costs a second or two.
  start_replica 1
  wait_ready 1
  for (( i = 2; i <= n; i++ )); do start_replica "$i"; done
  [ "$n" -lt 2 ] || wait_ready $(seq 2 "$n")
  trap - ERR
  say "$n replica(s) ready behind http://127.0.0.1:$lb_port (ws://127.0.0.1:$lb_port/v1/stream) in $(( SECONDS - started )) s; run directory $run_dir"
}

state_of() {
  # ready: alive, /readyz 200, in HAProxy's rotation. draining: alive and being stopped
  # (restart's SIGTERM, HAProxy's drain or maintenance state, or a replica that was ready
  # and now refuses connections or answers 503, as a server does once it has been sent
  # SIGTERM). down: no process, or one that is not in rotation (starting, or not answering
  # at all: HAProxy's checks take such a replica out).
  local i="$1" probe status
  replica_pid "$i" >/dev/null || { echo down; return; }
  [ -e "$(marker "$i" draining)" ] && { echo draining; return; }
  status="$(haproxy_status "$i")"
  case "$status" in DRAIN* | MAINT*) echo draining; return ;; esac
  probe="$(py probe "$(replica_port "$i")")"
  if [ "$probe" = ready ] || [ "$probe" = warming ]; then
    if [[ "$status" == UP* ]] || { [ -z "$status" ] && ! haproxy_pid >/dev/null; }; then echo ready; else echo down; fi
  elif [ "$probe" != timeout ] && [ -e "$(marker "$i" served)" ]; then
    echo draining
  else
    echo down
  fi
}

# `up N` on a fleet of N replicas whose HAProxy has died (killed, or crashed): HAProxy again,
# on the same configuration, and the running replicas back in its rotation.
restart_haproxy() {
  load_fleet
  local started=$SECONDS i
  [ -f "$run_dir/haproxy.cfg" ] || render_config
  rm -f "$sock"
  echo "--- $prog: HAProxy restarted at $(date -u +%FT%TZ)" >> "$run_dir/haproxy.log"
  start_haproxy || die "HAProxy did not start again (its log: $run_dir/haproxy.log)"
  local running=()
  for (( i = 1; i <= replicas; i++ )); do replica_pid "$i" >/dev/null && running+=("$i"); done
  wait_ready "${running[@]}"
  say "HAProxy was not running: restarted on http://127.0.0.1:$lb_port in front of replica(s) ${running[*]} in $(( SECONDS - started )) s"
}

cmd_status() {
  [ "$#" -eq 0 ] || usage
  load_fleet
  local i pid
  local running=0
  for (( i = 1; i <= replicas; i++ )); do
    pid="$(replica_pid "$i" || echo -)"
    [ "$pid" = - ] || running=1
    echo "$i $(replica_port "$i") $pid $(state_of "$i")"
  done
  if ! haproxy_pid >/dev/null; then
    warn "HAProxy is not running: nothing reaches the replicas through 127.0.0.1:$lb_port ($prog up $replicas starts it again)"
    # Replicas running behind no HAProxy serve nobody, whatever their own state: status fails.
    # (A fleet stopped by `down` is only down.)
    [ "$running" -eq 0 ] || return 1
  fi
}

cmd_kill() {
  [ "$#" -eq 1 ] || usage
  lock
  load_fleet
  check_index "$1"
  set -- "$(decimal "$1")"
  local pid
  if ! pid="$(replica_pid "$1")"; then
    say "replica $1 is already down"
    return 0
  fi
  kill -KILL "$pid"
  wait_gone "$pid" 10 || die "replica $1 (pid $pid) is still there 10 s after SIGKILL"
  rm -f "$(marker "$1" draining)" "$(marker "$1" served)"
  say "replica $1 (port $(replica_port "$1"), pid $pid) killed; it stays down ($prog restart $1 starts it)"
}

cmd_restart() {
  [ "$#" -eq 1 ] || usage
  iik="$(iik_command)"
  lock
  load_fleet
  check_index "$1"
  set -- "$(decimal "$1")"
  local i="$1" pid started=$SECONDS
  haproxy_pid >/dev/null || warn "HAProxy is not running; restarting replica $i anyway"
  if pid="$(replica_pid "$i")"; then
    touch "$(marker "$i" draining)"
    # New connections go to the other replicas from now on, as a Kubernetes Service stops
    # routing to a pod being terminated at the moment it is sent SIGTERM.
    py admin "$sock" "set server iik/iik$i state drain" 2>/dev/null || true
    kill -TERM "$pid"
    if ! wait_gone "$pid" "$stop_timeout"; then
      warn "replica $i (pid $pid) had not exited ${stop_timeout} s after SIGTERM; killing it"
      kill -KILL "$pid" 2>/dev/null || true
      wait_gone "$pid" 10 || die "replica $i (pid $pid) is still there after SIGKILL"
    fi
  fi
  rm -f "$(marker "$i" draining)"
  # Back in HAProxy's rotation as soon as its health checks pass (twice) again.
  py admin "$sock" "set server iik/iik$i state ready" 2>/dev/null || true
  if ! line="$(py free "$(replica_port "$i")")"; then
    die "port $(replica_port "$i") of replica $i is taken by another process: ${line#* }"
  fi
  start_replica "$i"
  wait_ready "$i" || exit 1
  say "replica $i restarted on port $(replica_port "$i") (pid $(replica_pid "$i")) in $(( SECONDS - started )) s"
}

# Every replica that is up reloads its models and API keys in place: SIGHUP, which `iik serve`
# answers by reloading (never by stopping: no connection is cut, no request dropped). All are
# signalled at once, then each one's log is read from where it stood until its "reload done
# (SIGHUP)" line. Exits 1 when a replica did not confirm, or skipped a model file.
cmd_reload() {
  [ "$#" -eq 0 ] || usage
  lock
  load_fleet
  local i pid line count failed=0 up=()
  local -A offset
  for (( i = 1; i <= replicas; i++ )); do
    if pid="$(replica_pid "$i")"; then
      offset[$i]=$(( $(stat -c %s "$(log_file "$i")" 2>/dev/null || echo 0) + 1 ))
      kill -HUP "$pid"
      up+=("$i")
    else
      warn "replica $i is down: not reloaded (it loads the models folders as they are when it starts)"
    fi
  done
  [ "${#up[@]}" -gt 0 ] || die "no replica is up to reload"
  for i in "${up[@]}"; do
    local deadline=$(( SECONDS + reload_timeout ))
    until line="$(tail -c "+${offset[$i]}" "$(log_file "$i")" | grep -m1 -F "reload done (SIGHUP)")"; do
      if ! replica_pid "$i" >/dev/null; then
        echo "$prog: error: replica $i exited while reloading; the end of its log, $(log_file "$i"):" >&2
        tail -n 15 "$(log_file "$i")" | sed 's/^/    /' >&2
        failed=1
        continue 2
      fi
      if [ "$SECONDS" -ge "$deadline" ]; then
        echo "$prog: error: replica $i did not confirm its reload within ${reload_timeout} s (log: $(log_file "$i"))" >&2
        failed=1
        continue 2
      fi
      sleep 0.1
    done
    say "replica $i: ${line#*reload done (SIGHUP) }"
    tail -c "+${offset[$i]}" "$(log_file "$i")" | grep -F -e "skipped model file" -e "API keys not reloaded" \
      | sed "s|^[A-Z]*: *||; s|^|$prog: replica $i: |" >&2 || true
    count=0
    [[ "$line" =~ ([0-9]+)\ file\(s\)\ skipped ]] && count="${BASH_REMATCH[1]}"
    [ "$count" -eq 0 ] || failed=1
  done
  [ "$failed" -eq 0 ] || exit 1
}

# Stops every process the run directory names: HAProxy first (no new connections), then
# the replicas with SIGTERM, SIGKILL for any still there after IIK_FLEET_STOP_TIMEOUT.
stop_all() {
  local pids=() names=() pid i file
  if pid="$(haproxy_pid)"; then pids+=("$pid"); names+=(HAProxy); fi
  for file in "$run_dir"/replica-*.pid; do
    [ -e "$file" ] && [ -n "${base_port:-}" ] || continue
    i="${file##*/replica-}"; i="${i%.pid}"
    if pid="$(replica_pid "$i")"; then pids+=("$pid"); names+=("replica $i"); fi
  done
  local k
  for k in "${!pids[@]}"; do kill -TERM "${pids[$k]}" 2>/dev/null || true; done
  for k in "${!pids[@]}"; do
    if ! wait_gone "${pids[$k]}" "$stop_timeout"; then
      warn "${names[$k]} (pid ${pids[$k]}) had not exited ${stop_timeout} s after SIGTERM; killing it"
      kill -KILL "${pids[$k]}" 2>/dev/null || true
      wait_gone "${pids[$k]}" 10 || warn "${names[$k]} (pid ${pids[$k]}) survived SIGKILL"
    fi
  done
  rm -f "$run_dir"/replica-*.pid "$run_dir"/replica-*.draining "$run_dir"/replica-*.served "$run_dir/haproxy.pid" "$sock"
  echo "${#pids[@]}"
}

cmd_down() {
  [ "$#" -eq 0 ] || usage
  if [ ! -d "$run_dir" ]; then
    say "nothing running (no run directory $run_dir)"
    return 0
  fi
  lock
  [ -f "$fleet_env" ] && load_fleet
  local count
  count="$(stop_all)"
  if [ "$count" -eq 0 ]; then
    say "nothing running from $run_dir"
  else
    say "stopped $count process(es); logs stay in $run_dir"
  fi
}

[ "$#" -ge 1 ] || usage
command="$1"
shift
case "$command" in
  up) cmd_up "$@" ;;
  status) cmd_status "$@" ;;
  kill) cmd_kill "$@" ;;
  restart) cmd_restart "$@" ;;
  reload) cmd_reload "$@" ;;
  down) cmd_down "$@" ;;
  -h | --help | help) usage ;;
  *) echo "$prog: unknown command '$command'" >&2; usage ;;
esac
