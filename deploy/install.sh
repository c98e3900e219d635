#!/usr/bin/env bash
# deploy/install.sh: installs Yonder's robot-PC stack as systemd services.
#
#   sudo deploy/install.sh [--config FILE] [--force]          # install on this machine
#   deploy/install.sh --dry-run                                # print what it would do
#   deploy/install.sh --root DIR                               # stage into DIR (an image)
#
# What it installs (paths on the target; under --root DIR they are written below DIR):
#   BINDIR/yonder                          the release binary (--binary), replaced atomically,
#                                          so running services keep their old binary until
#                                          restarted
#   /etc/yonder/robot.toml                 the stack configuration (--config); an existing
#                                          different one is kept unless --force (then the old
#                                          one is saved as robot.toml.bak)
#   /etc/systemd/system/yonder@.service    the service template, ExecStart rendered to BINDIR
#   /etc/systemd/system/yonder.target      Wants= the configuration's [stack] services
#   /etc/systemd/system/yonder@*.service.d/10-order.conf   the start order
#   /etc/sysusers.d/yonder.conf            the unprivileged user yonder
#   /etc/udev/rules.d/60-yonder-cpu-dma-latency.rules      /dev/cpu_dma_latency for group yonder
#   /etc/sysctl.d/90-yonder.conf           net.core.rmem_max for the gateway's receive buffer
# and then, on the live system only (not with --root): creates user yonder
# (systemd-sysusers, or useradd), reloads udev rules and runs `systemctl daemon-reload`.
# It never enables or starts anything: it prints the commands for that.
#
# Idempotent: a file whose content and mode are already right is left alone ("unchanged"),
# and a second run changes nothing. The configuration is validated with `yonder config
# check` before anything is written.
#
# Options:
#   --prefix DIR    installation prefix; the binary goes to DIR/bin (default /usr/local)
#   --bindir DIR    where the binary goes and ExecStart points (default PREFIX/bin)
#   --config FILE   the stack configuration to install (default config/robot.toml)
#   --binary FILE   the yonder binary to install (default $CARGO_TARGET_DIR/release/yonder,
#                   or target/release/yonder; build it with `cargo build --release -p yonder`)
#   --services "A B ..."  the services yonder.target starts (default: the configuration's
#                   [stack] services)
#   --root DIR      write everything below DIR and run no system command (default /)
#   --force         replace an existing, different /etc/yonder/robot.toml
#   --dry-run       print every step, change nothing
#   -h, --help      this text
#
# Step by step, with checks and troubleshooting: docs/deploy.md.
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
DEPLOY=$REPO/deploy

PREFIX=/usr/local
BINDIR=
CONFIG_SRC=$REPO/config/robot.toml
BINARY=
SERVICES=
ROOT=/
FORCE=0
DRY_RUN=0

CONFIG_PATH=/etc/yonder/robot.toml
UNIT_DIR=/etc/systemd/system
SYSUSERS_PATH=/etc/sysusers.d/yonder.conf
UDEV_PATH=/etc/udev/rules.d/60-yonder-cpu-dma-latency.rules
SYSCTL_PATH=/etc/sysctl.d/90-yonder.conf
# Must match yonder@.service: RuntimeDirectory=yonder, LogsDirectory=yonder.
RUN_DIR=/run/yonder
LOG_DIR=/var/log/yonder

die() {
  printf 'install.sh: %s\n' "$*" >&2
  exit 1
}
warn() { printf 'warning: %s\n' "$*" >&2; }
say() { printf '%s\n' "$*"; }

usage() {
  sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d' | sed 's/^# \{0,1\}//'
}

# ------------------------------------------------------------------------------ arguments

need_value() {
  [[ $# -ge 2 && -n $2 ]] || die "$1 needs a value (see --help)"
}

while [[ $# -gt 0 ]]; do
  case $1 in
    --*=*)
      opt=${1%%=*}
      val=${1#*=}
      shift
      set -- "$opt" "$val" "$@"
      continue
      ;;
    --prefix) need_value "$@"; PREFIX=$2; shift 2 ;;
    --bindir) need_value "$@"; BINDIR=$2; shift 2 ;;
    --config) need_value "$@"; CONFIG_SRC=$2; shift 2 ;;
    --binary) need_value "$@"; BINARY=$2; shift 2 ;;
    --services) need_value "$@"; SERVICES=$2; shift 2 ;;
    --root) need_value "$@"; ROOT=$2; shift 2 ;;
    --force) FORCE=1; shift ;;
    --dry-run) DRY_RUN=1; shift ;;
    -h | --help) usage; exit 0 ;;
    *) die "unknown argument '$1' (see --help)" ;;
  esac
done

BINDIR=${BINDIR:-${PREFIX%/}/bin}
BINARY=${BINARY:-${CARGO_TARGET_DIR:-$REPO/target}/release/yonder}

# Paths end up in unit files and sed replacements: keep them to characters that need no
# quoting in either.
for p in "$PREFIX" "$BINDIR" "$ROOT"; do
  [[ $p == /* ]] || die "'$p': must be an absolute path"
  [[ $p =~ ^[A-Za-z0-9._/+-]+$ ]] || die "'$p': only letters, digits and . _ / + - are allowed"
done
[[ -f $BINARY && -x $BINARY ]] ||
  die "$BINARY: no yonder binary there; build it with \`cargo build --release -p yonder\` or pass --binary FILE"
[[ -f $CONFIG_SRC && -r $CONFIG_SRC ]] || die "$CONFIG_SRC: cannot read the configuration (--config)"

LIVE=0
[[ ${ROOT%/} == "" ]] && LIVE=1
if [[ $LIVE == 1 && $DRY_RUN == 0 && $EUID -ne 0 ]]; then
  die "installing on this system needs root: sudo $0 ...  (or --dry-run, or --root DIR)"
fi

# The path of a target file in the tree being written.
dest() { printf '%s%s' "${ROOT%/}" "$1"; }

WORK=$(mktemp -d "${TMPDIR:-/tmp}/yonder-install.XXXXXX")
trap 'rm -rf "$WORK"' EXIT

# ------------------------------------------------------------------------------ actions

# Runs a command, or only prints it under --dry-run.
act() {
  if [[ $DRY_RUN == 1 ]]; then
    say "would run: $*"
  else
    say "run: $*"
    "$@"
  fi
}

# install_file SRC DEST MODE: copies SRC to DEST with MODE unless it is already there with
# that content and mode. The copy is written next to DEST and renamed over it, so a reader
# (a running service, systemd) sees the old file or the new one, never half of one.
install_file() {
  local src=$1 dst=$2 mode=$3
  if [[ -f $dst ]] && cmp -s "$src" "$dst" && [[ $(stat -c %a "$dst") == "${mode#0}" ]]; then
    say "unchanged   $dst"
    return
  fi
  if [[ $DRY_RUN == 1 ]]; then
    say "would install $dst (mode $mode)"
    return
  fi
  mkdir -p "$(dirname "$dst")"
  local tmp
  tmp=$(mktemp "$(dirname "$dst")/.$(basename "$dst").XXXXXX")
  install -m "$mode" "$src" "$tmp"
  mv -f "$tmp" "$dst"
  say "installed   $dst"
}

# The [stack] services of a resolved configuration (`yonder config check` output), one line.
stack_services() {
  awk '
    /^\[/ { in_stack = ($0 == "[stack]"); next }
    in_stack && /^services[[:space:]]*=/ { collecting = 1 }
    collecting {
      line = $0
      while (match(line, /"[^"]*"/)) {
        printf "%s ", substr(line, RSTART + 1, RLENGTH - 2)
        line = substr(line, RSTART + RLENGTH)
      }
      if ($0 ~ /\]/) exit
    }
  ' "$1"
}

# A string value of [stack] in a resolved configuration.
stack_value() {
  awk -v key="$2" '
    /^\[/ { in_stack = ($0 == "[stack]"); next }
    in_stack && $1 == key && match($0, /"[^"]*"/) { print substr($0, RSTART + 1, RLENGTH - 2); exit }
  ' "$1"
}

# ------------------------------------------------------------------------------ plan

say "Yonder install: binary $BINARY -> $(dest "$BINDIR")/yonder, config $CONFIG_SRC -> $(dest "$CONFIG_PATH")"
[[ $DRY_RUN == 1 ]] && say "(dry run: nothing is changed)"
[[ $LIVE == 0 ]] && say "(staging below $ROOT: no system command is run)"

# Which configuration the services will read: the new one, or an existing one that is kept.
CONFIG_DST=$(dest "$CONFIG_PATH")
CONFIG_ACTION=install
if [[ -f $CONFIG_DST ]]; then
  if cmp -s "$CONFIG_SRC" "$CONFIG_DST"; then
    CONFIG_ACTION=unchanged
  elif [[ $FORCE == 1 ]]; then
    CONFIG_ACTION=replace
  else
    CONFIG_ACTION=keep
  fi
fi
EFFECTIVE_CONFIG=$CONFIG_SRC
[[ $CONFIG_ACTION == keep ]] && EFFECTIVE_CONFIG=$CONFIG_DST

# Validate it before anything is written; the resolved form has every default filled in.
if ! "$BINARY" config check "$EFFECTIVE_CONFIG" >"$WORK/resolved.toml" 2>"$WORK/check.err"; then
  cat "$WORK/check.err" >&2
  die "$EFFECTIVE_CONFIG: invalid configuration (see above); nothing was installed"
fi
say "checked     $EFFECTIVE_CONFIG: valid"

if [[ -z $SERVICES ]]; then
  SERVICES=$(stack_services "$WORK/resolved.toml")
fi
read -r -a SERVICE_LIST <<<"$SERVICES"
[[ ${#SERVICE_LIST[@]} -gt 0 ]] ||
  die "no services to start: $EFFECTIVE_CONFIG lists no [stack] services (or pass --services)"
WANTS=
for s in "${SERVICE_LIST[@]}"; do
  [[ $s =~ ^[a-z][a-z0-9-]*$ ]] || die "service name '$s': only lower-case letters, digits and -"
  WANTS+="${WANTS:+ }yonder@$s.service"
done
say "services    ${SERVICE_LIST[*]}"

# The unit makes exactly these paths writable; a configuration pointing elsewhere would
# fail at start with a read-only file system.
root_path=$(stack_value "$WORK/resolved.toml" root-path)
log_dir=$(stack_value "$WORK/resolved.toml" log-dir)
case $root_path in
  "$RUN_DIR"/*) ;;
  *) warn "[stack] root-path = \"$root_path\": the units only allow $RUN_DIR/<stack> (RuntimeDirectory=yonder); use e.g. \"$RUN_DIR/robot\"" ;;
esac
case $log_dir in
  "" | "$LOG_DIR" | "$LOG_DIR"/*) ;;
  *) warn "[stack] log-dir = \"$log_dir\": the units only allow $LOG_DIR (LogsDirectory=yonder)" ;;
esac

# ------------------------------------------------------------------------------ files

install_file "$BINARY" "$(dest "$BINDIR")/yonder" 0755

case $CONFIG_ACTION in
  install | unchanged) install_file "$CONFIG_SRC" "$CONFIG_DST" 0644 ;;
  replace)
    act cp -p "$CONFIG_DST" "$CONFIG_DST.bak"
    install_file "$CONFIG_SRC" "$CONFIG_DST" 0644
    ;;
  keep)
    say "kept        $CONFIG_DST: it differs from $CONFIG_SRC"
    say "            (see \`diff -u $CONFIG_DST $CONFIG_SRC\`; --force replaces it and keeps a .bak)"
    ;;
esac

render() {
  sed -e "s|@BINDIR@|$BINDIR|g" -e "s|@SERVICES@|$WANTS|g" "$1" >"$2"
  if grep -n '@[A-Z_][A-Z_]*@' "$2" >&2; then
    die "$1: placeholder left after rendering (see above)"
  fi
}

mkdir -p "$WORK/units"
for unit in yonder@.service yonder.target; do
  render "$DEPLOY/systemd/$unit" "$WORK/units/$unit"
  install_file "$WORK/units/$unit" "$(dest "$UNIT_DIR")/$unit" 0644
  grep -E '^(ExecStart|Wants)=' "$WORK/units/$unit" | sed 's/^/              /'
done
for dropin in "$DEPLOY"/systemd/yonder@*.service.d/*.conf; do
  rel=${dropin#"$DEPLOY/systemd/"}
  install_file "$dropin" "$(dest "$UNIT_DIR")/$rel" 0644
done
install_file "$DEPLOY/sysusers.d/yonder.conf" "$(dest "$SYSUSERS_PATH")" 0644
install_file "$DEPLOY/udev/60-yonder-cpu-dma-latency.rules" "$(dest "$UDEV_PATH")" 0644
install_file "$DEPLOY/sysctl.d/90-yonder.conf" "$(dest "$SYSCTL_PATH")" 0644

# ------------------------------------------------------------------------------ system

if [[ $LIVE == 1 ]]; then
  if command -v systemd-sysusers >/dev/null 2>&1; then
    act systemd-sysusers "$SYSUSERS_PATH"
  elif command -v useradd >/dev/null 2>&1; then
    if getent passwd yonder >/dev/null; then
      say "unchanged   user yonder"
    else
      act useradd --system --user-group --no-create-home --home-dir / \
        --shell /usr/sbin/nologin --comment "Yonder robot services" yonder
    fi
    if getent group dialout >/dev/null && ! id -nG yonder 2>/dev/null | grep -qw dialout; then
      act usermod -a -G dialout yonder
    fi
  else
    die "neither systemd-sysusers nor useradd found: create the system user 'yonder' (group yonder, member of dialout) by hand"
  fi

  if command -v sysctl >/dev/null 2>&1; then
    act sysctl -q -p "$SYSCTL_PATH"
  else
    say "skipped     sysctl: not found (the setting applies at next boot)"
  fi

  if command -v udevadm >/dev/null 2>&1 && [[ -d /run/udev ]]; then
    act udevadm control --reload-rules
    act udevadm trigger --subsystem-match=misc --sysname-match=cpu_dma_latency
  else
    say "skipped     udev reload: udevd is not running here (the rule applies at next boot)"
  fi

  if [[ -d /run/systemd/system ]]; then
    act systemctl daemon-reload
  else
    say "skipped     systemctl daemon-reload: systemd is not running here"
  fi
else
  say "skipped     user, udev and systemd steps (--root): run them on the target:"
  say "            systemd-sysusers; udevadm control --reload-rules; systemctl daemon-reload"
fi

# ------------------------------------------------------------------------------ next steps

cat <<EOF

Next steps:
  sudo systemctl enable --now yonder.target      # start the stack now and at every boot
  systemctl status 'yonder@*'                     # every service: active (running), its STATUS=
  journalctl -u yonder@control -f                 # one service's log, live
  sudo -u yonder $BINDIR/yonder stats --config $CONFIG_PATH
                                                  # rates, latencies, loop timing (as the
                                                  # services' user: the bus is theirs)
After an upgrade (this script again): sudo systemctl restart yonder.target
More, including what to do when real time is refused: docs/deploy.md
EOF
