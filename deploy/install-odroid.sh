#!/usr/bin/env bash
# Install rospo-agents on the ROSPO platform's ODROID (Ubuntu, armhf or arm64; amd64 works too).
#
#   sudo deploy/install-odroid.sh [--dry-run] [--with-zenohd] [--no-enable]
#
# What it does, each step safe to repeat (idempotent):
#   1. apt packages: Python 3 with venv and pip, numpy from the distribution (PyPI has no armhf
#      numpy wheels; on armhf matplotlib too), udev;
#   2. a dedicated system user (default "rospo") in the serial devices' group (dialout);
#   3. a virtualenv (default /opt/rospo-agents/venv) with --system-site-packages, so the
#      distribution's numpy is used, and `pip install` of this checkout into it;
#   4. the udev rule: FTDI latency timer = 1 ms, stable names /dev/rospo-esc, /dev/rospo-servo;
#   5. configuration in /etc/rospo-agents (rig.toml, zenoh/router-odroid.json5, agents.env),
#      copied only where absent: local edits are kept;
#   6. the systemd units (rospo-zenohd, rospo-hardware, rospo-agents), daemon-reload; the router
#      is enabled when zenohd is installed (--with-zenohd adds Eclipse's Zenoh apt repository
#      and installs it). Nothing is started, and nothing ever passes --arm.
#
# --dry-run prints every command instead of running it (no root needed, nothing changes).
# Paths can be moved with ROSPO_PREFIX, ROSPO_ETC, ROSPO_STATE and ROSPO_USER.
set -euo pipefail

DRY_RUN=0
WITH_ZENOHD=0
ENABLE=1

usage() {
    sed -n '2,22p' "$0" | sed 's/^# \{0,1\}//'
}

while [[ $# -gt 0 ]]; do
    case "$1" in
        --dry-run) DRY_RUN=1 ;;
        --with-zenohd) WITH_ZENOHD=1 ;;
        --no-enable) ENABLE=0 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install-odroid.sh: unknown option: $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PREFIX="${ROSPO_PREFIX:-/opt/rospo-agents}"
ETC="${ROSPO_ETC:-/etc/rospo-agents}"
STATE="${ROSPO_STATE:-/var/lib/rospo-agents}"
USER_NAME="${ROSPO_USER:-rospo}"
VENV="$PREFIX/venv"
UNIT_DIR=/etc/systemd/system
UDEV_RULE=/etc/udev/rules.d/99-rospo.rules

# Run a command, or print it under --dry-run.
run() {
    if [[ $DRY_RUN -eq 1 ]]; then
        printf '+ %s\n' "$*"
    else
        "$@"
    fi
}

# Install a file only if the target is absent (configuration the lab edits in place).
install_if_absent() {
    local mode="$1" from="$2" to="$3"
    if [[ -e "$to" ]]; then
        echo "keeping existing $to"
    else
        run install -D -m "$mode" "$from" "$to"
    fi
}

say() { echo "== $*"; }

# Install a systemd unit with this installation's paths and user in place of the defaults.
install_unit() {
    local unit="$1" to="$UNIT_DIR/$1"
    local script="s|/opt/rospo-agents|$PREFIX|g; s|/etc/rospo-agents|$ETC|g; \
s|/var/lib/rospo-agents|$STATE|g; s|^User=rospo$|User=$USER_NAME|; s|^Group=rospo$|Group=$USER_NAME|"
    if [[ $DRY_RUN -eq 1 ]]; then
        printf '+ sed %q %s > %s\n' "$script" "$SRC/deploy/systemd/$unit" "$to"
    else
        sed "$script" "$SRC/deploy/systemd/$unit" > "$to.tmp"
        chmod 0644 "$to.tmp"
        mv "$to.tmp" "$to"
    fi
}

if [[ $DRY_RUN -eq 0 && $EUID -ne 0 ]]; then
    echo "install-odroid.sh: run as root (sudo), or with --dry-run" >&2
    exit 1
fi
if [[ ! -f "$SRC/pyproject.toml" ]]; then
    echo "install-odroid.sh: $SRC is not a rospo-agents checkout (no pyproject.toml)" >&2
    exit 1
fi

ARCH="$(dpkg --print-architecture 2>/dev/null || uname -m)"
case "$ARCH" in
    armhf|arm64|amd64) ;;
    *) echo "warning: untested architecture $ARCH" >&2 ;;
esac
if [[ -r /etc/os-release ]]; then
    # shellcheck disable=SC1091
    . /etc/os-release
    [[ "${ID:-}" == ubuntu ]] || echo "warning: made for Ubuntu, this is ${ID:-unknown}" >&2
fi
say "rospo-agents from $SRC -> $VENV ($ARCH)"

# 1. packages ----------------------------------------------------------------------------------
# build-essential + python3-dev: `pip install` compiles the estimator with mypyc (setup.py; it
# falls back to pure Python, about 3x slower, without a compiler)
PACKAGES=(python3 python3-venv python3-pip python3-dev build-essential python3-numpy udev
          ca-certificates)
if [[ "$ARCH" == armhf ]]; then
    # no armhf wheels on PyPI for these: the distribution's builds, and what a source build of a
    # newer one needs if pip insists
    PACKAGES+=(python3-matplotlib gfortran libopenblas-dev pkg-config)
fi
say "apt packages: ${PACKAGES[*]}"
run apt-get update
run env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "${PACKAGES[@]}"

if [[ $WITH_ZENOHD -eq 1 ]]; then
    say "zenohd from Eclipse's Zenoh apt repository"
    ZENOH_LIST=/etc/apt/sources.list.d/zenoh.list
    if [[ ! -e "$ZENOH_LIST" ]]; then
        if [[ $DRY_RUN -eq 1 ]]; then
            printf '+ write %s\n' "$ZENOH_LIST"
        else
            echo "deb [trusted=yes] https://download.eclipse.org/zenoh/debian-repo/ /" > "$ZENOH_LIST"
        fi
    fi
    run apt-get update
    run env DEBIAN_FRONTEND=noninteractive apt-get install -y zenoh
fi

# 2. user --------------------------------------------------------------------------------------
say "system user $USER_NAME (groups: dialout)"
if id "$USER_NAME" >/dev/null 2>&1; then
    run usermod -a -G dialout "$USER_NAME"
else
    run useradd --system --create-home --home-dir "$STATE" --shell /usr/sbin/nologin \
        --groups dialout "$USER_NAME"
fi
run install -d -o "$USER_NAME" -g "$USER_NAME" -m 0755 "$STATE"

# 3. virtualenv and the package ----------------------------------------------------------------
say "virtualenv $VENV (--system-site-packages: the distribution's numpy)"
if [[ ! -x "$VENV/bin/python" ]]; then
    run install -d -m 0755 "$PREFIX"
    run python3 -m venv --system-site-packages "$VENV"
fi
run "$VENV/bin/python" -m pip install --upgrade pip
# Wheels only for numpy and matplotlib: where PyPI has none (armhf) the distribution's copy in
# the system site-packages is used; if it is too old for pyproject's bounds, pip stops here and
# the fallback installs the package without them (they are then the distribution's versions).
if [[ $DRY_RUN -eq 1 ]]; then
    printf '+ %s\n' "$VENV/bin/python -m pip install --only-binary=numpy,matplotlib $SRC"
elif ! "$VENV/bin/python" -m pip install --only-binary=numpy,matplotlib "$SRC"; then
    echo "warning: numpy/matplotlib wheels missing and the distribution's are older than" \
         "pyproject asks; installing against the distribution's versions" >&2
    "$VENV/bin/python" -m pip install --no-deps "$SRC"
    # the rest of pyproject's dependencies (keep in step with pyproject.toml)
    "$VENV/bin/python" -m pip install "eclipse-zenoh>=1.0" "msgpack>=1.0" "pyserial>=3.5" \
        "typer>=0.12" "rich>=13" "mcap>=1.1" "tomli>=2.0; python_version < '3.11'"
fi
run "$VENV/bin/agents" --help

# 4. udev --------------------------------------------------------------------------------------
say "udev rule $UDEV_RULE (FTDI latency_timer = 1 ms, /dev/rospo-esc, /dev/rospo-servo)"
run install -D -m 0644 "$SRC/deploy/udev/99-rospo.rules" "$UDEV_RULE"
run udevadm control --reload-rules
run udevadm trigger --subsystem-match=tty --subsystem-match=usb-serial

# 5. configuration -----------------------------------------------------------------------------
say "configuration in $ETC"
install_if_absent 0644 "$SRC/deploy/rig/rospo.toml" "$ETC/rig.toml"
install_if_absent 0644 "$SRC/deploy/zenoh/router-odroid.json5" "$ETC/zenoh/router-odroid.json5"
install_if_absent 0644 "$SRC/deploy/systemd/agents.env" "$ETC/agents.env"

# 6. systemd -----------------------------------------------------------------------------------
say "systemd units in $UNIT_DIR"
for unit in rospo-zenohd.service rospo-hardware.service rospo-agents.service; do
    install_unit "$unit"
done
run systemctl daemon-reload
if [[ $ENABLE -eq 1 ]]; then
    if command -v zenohd >/dev/null 2>&1 || [[ $WITH_ZENOHD -eq 1 ]]; then
        run systemctl enable rospo-zenohd.service
    else
        echo "zenohd not installed: rospo-zenohd.service left disabled (--with-zenohd installs it)"
    fi
fi

say "done. Before any armed run follow deploy/README.md, \"Running on the rig\"."
