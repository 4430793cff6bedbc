#!/usr/bin/env bash
# `calcmesh mesh` on the default phantom with its 8k-element heart and with a 100k-element
# heart (issue 22: the working region keeps the cost with the calcification, not the heart).
# Runs alternate (8k, 100k, 8k, ...) so a drifting machine load hits both alike; prints the
# median wall times and their ratio. Usage: scripts/bench-heart-size.sh [RUNS] [CALCMESH]
set -euo pipefail
runs="${1:-5}"
bin="${2:-target/release/calcmesh}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
"$bin" -q phantom --out "$work/p8k"
"$bin" -q phantom --out "$work/p100k" --heart-elements 100000
one() { # prints the wall seconds of one `mesh` run on phantom $1
    local t0 t1
    t0=$(date +%s.%N)
    "$bin" -q mesh --seg "$work/$1/calcification_truth.nii.gz" --heart "$work/$1/heart.inp" --out "$work/out-$1" >/dev/null
    t1=$(date +%s.%N)
    awk -v a="$t0" -v b="$t1" 'BEGIN {print b - a}'
}
median() { sort -g | awk '{a[NR]=$1} END {print (NR % 2) ? a[(NR+1)/2] : (a[NR/2] + a[NR/2+1]) / 2}'; }
one p8k >/dev/null; one p100k >/dev/null # warm-up
: >"$work/t8k"; : >"$work/t100k"
for _ in $(seq "$runs"); do
    one p8k >>"$work/t8k"
    one p100k >>"$work/t100k"
done
a=$(median <"$work/t8k"); b=$(median <"$work/t100k")
printf 'mesh, 8k-element heart:   %.2f s (median of %d)\n' "$a" "$runs"
printf 'mesh, 100k-element heart: %.2f s (median of %d)\n' "$b" "$runs"
awk -v a="$a" -v b="$b" 'BEGIN {printf "ratio 100k / 8k: %.2f\n", b / a}'
