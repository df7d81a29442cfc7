#!/usr/bin/env bash
# The issue-4 learning comparison: every method x seed as one `structrl train` run, one after
# another (each run uses both cores), then the summary table and the plot.
#   bash bench/learning_sweep.sh CHECKPOINT OUT_DIR STEPS "structrl gaussian flow_sde" "0 1 2" [train args...]
set -euo pipefail
ckpt=$1 out=$2 steps=$3 methods=$4 seeds=$5
shift 5
py=${PYTHON:-.venv/bin/python}
mkdir -p "$out"
for seed in $seeds; do
  for m in $methods; do
    [ -f "$out/$m-s$seed/summary.json" ] && continue  # finished before: the sweep resumes
    echo "== $m seed $seed $(date +%T)"
    "$py" -m services.cli train --checkpoint "$ckpt" --method "$m" --seed "$seed" \
      --total-env-steps "$steps" --out-dir "$out" --run-id "$m-s$seed" "$@"
  done
done
# run directories only: a resumed sweep's output folder also holds the last plot
"$py" bench/learning_summary.py "$out"/*/
"$py" -m services.cli plot --runs "$out"/*/ --out "$out/learning_curves.png"
