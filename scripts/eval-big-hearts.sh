#!/usr/bin/env bash
# `calcmesh eval-mesh` over 8 phantoms with large heart meshes (150k to 274k hexahedra,
# seeds 700-707, presets cycled), the phantoms' 3x truth as y_ca2: success, Dice, HD95 and
# quality per configuration, in OUT/table.md. Fine heart surfaces are where TetGen can fail
# on the background's refinement lattice (the `refinement_reduced` fallback).
# Usage: scripts/eval-big-hearts.sh [OUT] [CALCMESH]
set -euo pipefail
out="${1:-big-hearts}"
bin="${2:-target/release/calcmesh}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
counts=(150000 200000 250000 300000 350000 150000 250000 350000)
presets=(default moderate severe default mild default severe moderate)
for i in "${!counts[@]}"; do
    p="$work/phantom-$i"
    "$bin" -q phantom --seed $((700 + i)) --preset "${presets[$i]}" --heart-elements "${counts[$i]}" --out "$p"
    c="$work/cases/big-$i-${counts[$i]}"
    mkdir -p "$c"
    mv "$p/calcification_truth_fine.nii.gz" "$c/y_ca2.nii.gz"
    mv "$p/heart.inp" "$c/heart.inp"
    rm -rf "$p"
done
"$bin" eval-mesh --cases "$work/cases" --out "$out"
