#!/usr/bin/env bash
# A user's install, checked: build the wheel from the working tree, install it into a fresh venv and run the shipped
# presets from a folder outside the checkout (a non-editable install has no zoo_configs/ next to it).
#
# Offline and fast (~1 min): the wheel is installed with --no-deps, and the fresh venv borrows the dependencies of the
# dev venv (.venv) through a .pth line placed after its own site-packages, so the wheel's sb3_guider is the one
# imported (checked), with no download of torch & co. Usage: bash .ci/wheel_smoke.sh [PYTHON] (default .venv/bin/python)
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PY=${1:-$ROOT/.venv/bin/python}
WORK=$(mktemp -d "${TMPDIR:-/tmp}/guider-wheel-smoke.XXXXXX")
trap 'rm -rf "$WORK"' EXIT
fail() {
    echo "wheel smoke: FAILED: $*" >&2
    exit 1
}
step() { echo "wheel smoke: $*" >&2; }

# 1. The wheel, from a copy of the tracked and untracked (not ignored) files: nothing is written into the checkout.
mkdir -p "$WORK/src" "$WORK/dist"
if git -C "$ROOT" rev-parse --git-dir >/dev/null 2>&1; then
    (cd "$ROOT" && git ls-files -z -co --exclude-standard | xargs -0 -I{} sh -c 'test -e "{}" -o -L "{}" && printf "%s\0" "{}"' |
        tar --null -T - -cf -) | tar -xf - -C "$WORK/src"
else
    cp -a "$ROOT/." "$WORK/src/"
fi
step "building the wheel"
"$PY" -m pip wheel -q --no-deps --no-build-isolation -w "$WORK/dist" "$WORK/src" >"$WORK/build.log" 2>&1 ||
    { cat "$WORK/build.log" >&2; fail "pip wheel"; }
WHEEL=$(ls "$WORK"/dist/sb3_guider-*.whl 2>/dev/null | head -1)
[ -n "$WHEEL" ] || fail "no wheel in $WORK/dist"
"$PY" - "$WHEEL" <<'PY' || fail "the wheel lacks shipped files"
import sys, zipfile
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
need = ["sb3_guider/configs/reproduce/quick.yml", "sb3_guider/configs/eval/maritime.yml",
        "sb3_guider/configs/train/iqn_maritime.yml", "sb3_guider/configs/zoo/iqn.yml",
        "sb3_guider/configs/evolution/prompts/v1/system.txt", "sb3_guider/configs/evolution/seeds/head_on.py",
        "sb3_guider/configs/guidance/prompts/navigation_v1.txt", "guider_envs/__init__.py"]
missing = [n for n in need if n not in names]
if missing:
    sys.exit(f"missing from {sys.argv[1]}: {missing}")
PY

# 2. A fresh venv with only the wheel installed; the dependencies come from the dev venv.
step "installing $(basename "$WHEEL") into a fresh venv"
BASE=$("$PY" -c 'import sys; print(sys._base_executable)')
"$BASE" -m venv --without-pip "$WORK/venv"
VPY="$WORK/venv/bin/python"
"$PY" -m pip --python "$VPY" install -q --no-deps --no-index "$WHEEL" || fail "pip install of the wheel"
DEPS=$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
SITE=$("$VPY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
echo "$DEPS" >"$SITE/zz_dev_venv_dependencies.pth"

# 3. From a folder outside the checkout, with nothing of the checkout on the path.
mkdir -p "$WORK/elsewhere"
cd "$WORK/elsewhere"
unset PYTHONPATH
export OMP_NUM_THREADS=1 MPLBACKEND=Agg
"$VPY" - "$WORK/venv" <<'PY' || fail "sb3_guider is not imported from the wheel"
import sys
import guider_envs, sb3_guider
from sb3_guider.common.resources import config_root
from sb3_guider.evolution.operators import load_seed_library
for module in (sb3_guider, guider_envs):
    assert module.__file__.startswith(sys.argv[1]), f"{module.__name__} imported from {module.__file__}"
assert config_root().is_dir() and str(config_root()).startswith(sys.argv[1]), config_root()
assert len(load_seed_library()) >= 5
PY
GUIDER="$WORK/venv/bin/guider"
[ -x "$GUIDER" ] || fail "no guider console script"
step "guider --version"
"$GUIDER" --version || fail "guider --version"
step "guider demo"
"$GUIDER" demo --world maritime --robots 3 --obstacles 2 --vortices 2 --max-steps 60 --out demo >"$WORK/demo.log" 2>&1 ||
    { cat "$WORK/demo.log" >&2; fail "guider demo"; }
step "guider reproduce --preset quick --dry-run"
"$GUIDER" reproduce --preset quick --dry-run --out quick >"$WORK/reproduce.log" 2>&1 ||
    { cat "$WORK/reproduce.log" >&2; fail "guider reproduce --preset quick --dry-run"; }
grep -q "maritime/train" "$WORK/reproduce.log" || { cat "$WORK/reproduce.log" >&2; fail "the dry run lists no training unit"; }
step "guider evaluate --protocol quick (a shipped protocol by name)"
"$GUIDER" evaluate --methods iapf --protocol quick --trials 1 --no-trajectories --no-progress --out eval >"$WORK/eval.log" 2>&1 ||
    { cat "$WORK/eval.log" >&2; fail "guider evaluate --protocol quick"; }
[ -s eval/table.md ] || fail "guider evaluate wrote no table.md"
step "the shipped protocols and zoo configs by name"
"$VPY" -c 'from sb3_guider.evaluation import load_protocol; assert load_protocol("maritime").name' ||
    fail "load_protocol('maritime')"
"$VPY" - <<'PY' || fail "python -m sb3_guider.zoo: --conf-file iqn"
import argparse
from sb3_guider.zoo.cli import _shipped_conf_file
args = _shipped_conf_file(["--conf-file", "iqn"], argparse.Namespace(conf_file="iqn"))
assert args[1].endswith("sb3_guider/configs/zoo/iqn.yml"), args
PY
step "passed"
