# shellcheck shell=bash
# Shared by scripts/sim and scripts/test: create or update .venv from pyproject.toml.
#
# ensure_venv EXTRAS   install the project (editable) with the given extras ("sim", "dev")
#                      into .venv, again only when pyproject.toml or the extras changed.
# check_gl             make sure MuJoCo can open an offscreen GL context (EGL, else OSMesa)
#                      and say which Debian packages to install when it cannot.

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
VENV="$ROOT/.venv"
PY="${PYTHON:-python3}"

die() {
    echo "robot: error: $*" >&2
    exit 2
}

ensure_venv() {
    local extras="$1"
    if ! command -v "$PY" >/dev/null 2>&1; then
        die "$PY not found; install Python 3.11 or newer (Debian 12: sudo apt install python3 python3-venv)"
    fi
    if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
        die "Python >= 3.11 is needed; $PY is $("$PY" -c 'import platform; print(platform.python_version())')"
    fi
    if [ ! -x "$VENV/bin/python" ]; then
        echo "creating $VENV" >&2
        "$PY" -m venv "$VENV" || die "could not create a venv (Debian 12: sudo apt install python3-venv)"
    fi
    local stamp="$VENV/.installed-$extras"
    local want
    want="$(cat "$ROOT/pyproject.toml" | sha256sum | cut -d' ' -f1)"
    if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
        local log="$VENV/install-$extras.log"
        echo "installing the project with extras [$extras] into $VENV (log: $log)" >&2
        if ! { "$VENV/bin/python" -m pip install --upgrade pip &&
            "$VENV/bin/python" -m pip install -e "${ROOT}[$extras]"; } >"$log" 2>&1; then
            tail -n 30 "$log" >&2
            die "installing the project failed; the whole log is in $log"
        fi
        echo "$want" >"$stamp"
    fi
}

check_gl() {
    local backend
    for backend in egl osmesa; do
        if MUJOCO_GL=$backend "$VENV/bin/python" -c \
            'import mujoco; c = mujoco.GLContext(64, 64); c.make_current(); c.free()' >/dev/null 2>&1; then
            export MUJOCO_GL=$backend
            return 0
        fi
    done
    die "MuJoCo cannot render offscreen: install EGL (sudo apt install libegl1 libgl1-mesa-dri) or OSMesa (sudo apt install libosmesa6)"
}
