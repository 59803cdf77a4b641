#!/usr/bin/env bash
# navrl set-up from a fresh clone: one command installs and runs the quickstart, one installs
# and runs the tests (what CI runs: .ci/run is `bash setup.sh test`).
#
#   ./setup.sh quickstart [ARGS]  install, then `navrl quickstart ARGS` (default: the tiny
#                                 preset and the GRPO-vs-placebo probe, ~5 min on 2 cores;
#                                 `--config deploy/configs/quickstart.yaml`: the full one)
#   ./setup.sh test [PYTEST ARGS] install, then ruff check, ruff format --check and pytest
#   ./setup.sh test-all [ARGS]    the same with every test: the slow ones too (-m ''; without
#                                 a CUDA device the gpu ones are deselected); not run by CI
#   ./setup.sh install            install only (.venv in this folder)
#   ./setup.sh system             apt-get install the system libraries rendering needs (root)
#   ./setup.sh slurm              apt-get install Slurm and munge (local_cluster.sh; root)
#   ./setup.sh check              check those libraries and offscreen rendering, install nothing
#
# What it installs, into ./.venv (created with $PYTHON, default python3; 3.10 or newer):
#   1. torch, before anything else, as $NAVRL_TORCH (default torch==2.13.0). Where the
#      package index serves CUDA builds (PyPI on x86_64 Linux), a plain `torch` is a
#      multi-GB CUDA build; for the CPU build set
#      NAVRL_TORCH_INDEX=https://download.pytorch.org/whl/cpu. On machines of this project's
#      kind torch==2.13.0 resolves to the CPU build that lies on the machine's disk. For a
#      GPU: NAVRL_TORCH_INDEX=https://download.pytorch.org/whl/cu<VERSION> (the index of your
#      CUDA version), or install torch into .venv yourself and set NAVRL_TORCH=keep.
#   2. the project, editable, with its test and Hugging Face extras: pip install -e ".[test,hf]".
# Reruns are quick: a torch already there is kept, and the project is reinstalled only when
# pyproject.toml changed.
#
# System libraries: MuJoCo renders offscreen with MUJOCO_GL=egl (Mesa's llvmpipe on a CPU),
# which needs libEGL, libGL and Mesa's EGL vendor and drivers: on Debian and Ubuntu the
# packages libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri. Or OSMesa: libosmesa6 and
# MUJOCO_GL=osmesa. A GPU machine with NVIDIA's driver has its own EGL vendor.
set -euo pipefail
cd "$(dirname "$0")"

APT_PACKAGES="libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri"
PYTHON="${PYTHON:-python3}"
VENV=".venv"
NAVRL_TORCH="${NAVRL_TORCH:-torch==2.13.0}"
NAVRL_TORCH_INDEX="${NAVRL_TORCH_INDEX:-}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"

say() { printf 'setup: %s\n' "$*" >&2; }
die() {
    printf 'setup: error: %s\n' "$*" >&2
    exit 1
}

usage() {
    sed -n '2,14p' "$0" | sed 's/^# \{0,1\}//'
}

# pip install, its output shown only when it fails (on success it is build back-ends'
# deprecation notices and this machine's local wheel folders' warnings).
pip_q() {
    local log status=0
    log="$(mktemp)"
    "$VENV/bin/python" -m pip install -q "$@" >"$log" 2>&1 || status=$?
    [ "$status" -eq 0 ] || grep -v '^WARNING: Location' "$log" >&2 || true
    rm -f "$log"
    [ "$status" -eq 0 ] || die "pip install $* failed (exit $status; its output is above)"
}

torch_version() {
    "$VENV/bin/python" -c 'import importlib.metadata as m; print(m.version("torch"))' 2>/dev/null
}

have_lib() { ldconfig -p 2>/dev/null | grep -q "[[:space:]]$1 "; }

# The shared libraries EGL rendering loads, by name; the Debian package of each after ':'.
missing_libs() {
    local missing=""
    have_lib libEGL.so.1 || missing="$missing libEGL.so.1:libegl1"
    have_lib libGL.so.1 || have_lib libOpenGL.so.0 || missing="$missing libGL.so.1:libgl1"
    have_lib libEGL_mesa.so.0 || missing="$missing libEGL_mesa.so.0:libegl-mesa0"
    # Mesa's software rasteriser: a DRI driver (Debian 12) or libgallium (Debian 13)
    local driver=""
    for pattern in /usr/lib/*/dri/swrast_dri.so /usr/lib/dri/swrast_dri.so \
        /usr/lib/*/libgallium-*.so /usr/lib64/dri/swrast_dri.so; do
        compgen -G "$pattern" >/dev/null && driver="$pattern"
    done
    [ -n "$driver" ] || missing="$missing swrast_dri.so:libgl1-mesa-dri"
    echo "$missing"
}

check_system() {
    command -v ldconfig >/dev/null 2>&1 || PATH="$PATH:/sbin:/usr/sbin"
    if [ "$MUJOCO_GL" != "egl" ]; then
        say "MUJOCO_GL=$MUJOCO_GL: the EGL library check is skipped (the render check still runs)"
        return 0
    fi
    local missing
    missing="$(missing_libs)"
    if [ -n "$missing" ]; then
        local libs="" pkgs=""
        for m in $missing; do
            libs="$libs ${m%%:*}"
            pkgs="$pkgs ${m##*:}"
        done
        die "offscreen rendering (MUJOCO_GL=egl) needs${libs}, not found by ldconfig." \
            "On Debian/Ubuntu: apt-get install -y${pkgs} (or: sudo ./setup.sh system; the full" \
            "set: $APT_PACKAGES). Or install libosmesa6 and set MUJOCO_GL=osmesa."
    fi
}

install_system() {
    command -v apt-get >/dev/null 2>&1 || die "no apt-get here: install the equivalents of" \
        "$APT_PACKAGES with this system's package manager"
    local sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    $sudo apt-get update
    $sudo apt-get install -y --no-install-recommends --no-upgrade $APT_PACKAGES  # installs what is missing
}

check_python() {
    command -v "$PYTHON" >/dev/null 2>&1 || die "no $PYTHON on PATH (navrl needs Python >= 3.10;" \
        "set PYTHON=/path/to/python3)"
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' ||
        die "$("$PYTHON" -V 2>&1) is too old: navrl needs Python >= 3.10 (set PYTHON=...)"
    "$PYTHON" -c 'import ensurepip, venv' 2>/dev/null ||
        die "$PYTHON cannot make a virtual environment: on Debian/Ubuntu apt-get install -y" \
            "python3-venv"
}

# One frame through MuJoCo's offscreen renderer, as the simulator workers render.
check_render() {
    local out
    if ! out="$("$VENV/bin/python" - 2>&1 <<'EOF'
import mujoco

model = mujoco.MjModel.from_xml_string(
    "<mujoco><worldbody><light pos='0 0 3'/><geom type='sphere' size='1' rgba='1 0 0 1'/>"
    "</worldbody></mujoco>"
)
data = mujoco.MjData(model)
mujoco.mj_forward(model, data)
with mujoco.Renderer(model, 16, 16) as renderer:
    renderer.update_scene(data)
    frame = renderer.render().astype(float)
red, green = frame[..., 0].mean(), frame[..., 1].mean()
assert red > 20 and red > 5 * green, f"the red sphere did not render (mean R {red}, G {green})"
EOF
)"; then
        printf '%s\n' "$out" | tail -5 >&2
        die "MuJoCo cannot render offscreen with MUJOCO_GL=$MUJOCO_GL (the error is above)." \
            "With egl: apt-get install -y $APT_PACKAGES; or apt-get install -y libosmesa6 and" \
            "set MUJOCO_GL=osmesa."
    fi
}

install() {
    check_python
    check_system
    if [ ! -x "$VENV/bin/python" ]; then
        say "creating $VENV with $("$PYTHON" -V 2>&1)"
        "$PYTHON" -m venv "$VENV"
        pip_q --upgrade pip
    fi
    if [ "$NAVRL_TORCH" = "keep" ]; then
        "$VENV/bin/python" -c 'import torch' 2>/dev/null ||
            die "NAVRL_TORCH=keep but $VENV has no torch: install one first (see the top of $0)"
    else
        local want="${NAVRL_TORCH#torch==}" have
        have="$(torch_version || true)"
        if [ -n "$have" ] && [ "${have%%+*}" = "$want" ]; then
            say "torch $have already installed"
        else
            say "installing $NAVRL_TORCH${NAVRL_TORCH_INDEX:+ from $NAVRL_TORCH_INDEX} (first:" \
                "the project's own torch>=2.3 would otherwise pull the newest build)"
            if [ -n "$NAVRL_TORCH_INDEX" ]; then
                pip_q "$NAVRL_TORCH" --index-url "$NAVRL_TORCH_INDEX"
            else
                pip_q "$NAVRL_TORCH"
            fi
            have="$(torch_version)"
            case "$NAVRL_TORCH" in
                torch==*) [ "${have%%+*}" = "$want" ] || die "asked for $NAVRL_TORCH, got torch $have" ;;
            esac
        fi
    fi
    local stamp="$VENV/.navrl-installed" hash
    hash="$(sha256sum pyproject.toml | cut -d' ' -f1)"
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$hash" ] &&
        "$VENV/bin/python" -c 'import rl_service, pytest, transformers' 2>/dev/null; then
        say "navrl already installed in $VENV"
    else
        say "installing navrl with its test and hf extras: pip install -e \".[test,hf]\""
        pip_q -e ".[test,hf]"
        echo "$hash" >"$stamp"
    fi
    "$VENV/bin/python" -c \
        "import rl_service, zenoh, mujoco, gymnasium, msgpack, yaml, safetensors, supervisor, torch" ||
        die "the installed environment does not import (see above)"
    check_render
    say "ready: torch $(torch_version)," \
        "MUJOCO_GL=$MUJOCO_GL renders; activate with: . $VENV/bin/activate"
}

# The venv's python, navrl and pytest first on PATH, for this script and what it starts.
activate() {
    set +u
    # shellcheck disable=SC1091
    . "$VENV/bin/activate"
    set -u
}

cmd="${1:-help}"
[ $# -gt 0 ] && shift
case "$cmd" in
    install)
        install
        ;;
    quickstart)
        install
        [ $# -gt 0 ] || set -- --config deploy/configs/quickstart_tiny.yaml --eval-episodes 2
        activate
        say "navrl quickstart $*"
        exec navrl quickstart "$@"
        ;;
    test)
        install
        activate
        say "ruff check ."
        ruff check .
        say "ruff format --check ."
        ruff format --check .
        say "pytest $*"
        exec pytest "$@"
        ;;
    test-all)
        install
        activate
        say "ruff check ."
        ruff check .
        say "ruff format --check ."
        ruff format --check .
        marks=""  # every test: pyproject's default run leaves out -m 'slow or gpu'
        if ! python -c 'import sys, torch; sys.exit(not torch.cuda.is_available())'; then
            marks="not gpu"
            say "no CUDA device: the gpu tests are deselected"
        fi
        say "pytest -m '$marks' $*"
        exec pytest -m "$marks" "$@"
        ;;
    system)
        install_system
        ;;
    slurm)
        # Debian's slurm-wlm (slurmctld, slurmd, sbatch, ...) and munge: what
        # deploy/slurm/local_cluster.sh runs and tests/test_slurm_cluster.py needs
        command -v apt-get >/dev/null 2>&1 || die "no apt-get here: install Slurm" \
            "(slurmctld, slurmd, its client commands) and munge with this system's package manager"
        sudo=""
        [ "$(id -u)" -eq 0 ] || sudo="sudo"
        $sudo apt-get update
        $sudo apt-get install -y --no-install-recommends --no-upgrade slurm-wlm munge
        ;;
    check)
        check_python
        check_system
        if [ -x "$VENV/bin/python" ]; then check_render; fi
        say "system libraries ok (MUJOCO_GL=$MUJOCO_GL)"
        ;;
    help | -h | --help)
        usage
        ;;
    *)
        usage >&2
        die "unknown command '$cmd' (one of: quickstart, test, test-all, install, system, check)"
        ;;
esac
