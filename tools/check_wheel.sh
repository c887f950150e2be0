#!/usr/bin/env bash
# The wheel as a user gets it: build it, install it (not editable) into a fresh venv, then run lio from an
# empty folder outside the checkout: the demo, the pretrained models by name, a filter run and a tuning
# study with the shipped search spaces. Usage: tools/check_wheel.sh [PYTHON]
set -euo pipefail
PYTHON=${1:-python3}
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
"$PYTHON" -m venv "$WORK/venv"
PIP="$WORK/venv/bin/python -m pip"
$PIP install --quiet --upgrade pip
$PIP install --quiet torch==2.13.0
$PIP wheel --quiet --no-deps -w "$WORK/dist" "$ROOT"
$PIP install --quiet "$WORK"/dist/lio-*.whl
mkdir "$WORK/empty"
cd "$WORK/empty"
LIO="$WORK/venv/bin/lio"
set -x
"$WORK/venv/bin/python" -c "import lio, pathlib; assert '$ROOT' not in str(pathlib.Path(lio.__file__).resolve())"
$LIO --help > /dev/null
$LIO models --pretrained
$LIO configs > /dev/null
$LIO simulate sim -n 10 --duration 20 --seed 3
$LIO filter sim/sim_000.h5 --checkpoint pyshoe --methods network,ekf,smoother --out filtered
test -f filtered/metrics.json
$LIO tune sim --checkpoint sim --trials 2 --methods ekf --out tuned
$LIO tune sim --checkpoint sim --trials 2 --methods ekf --space tune/no_rest --out tuned_no_rest
test -f tuned/tuned.yaml && test -f tuned_no_rest/tuned.yaml
$LIO train small --data sim --out run --max-epochs 1 --set optim.batch_size=32 > /dev/null
$LIO demo --out demo
test -f demo/summary.md
