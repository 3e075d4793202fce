#!/usr/bin/env bash
# The paper's protocol at CPU scale (benchmarks/RESULTS.md): policy 1 (k1 ~ U(1, 9),
# k2 = 50) and policy 2 (k1 = 9, k2 ~ U(10, 50)), each trained with MACOPO and with MAPG
# against the shipped FO expert `cpu-expert`, then both k-sweeps at N = 50 and N = 100
# on 1,000 fixed instances with the baselines and the PyVRP hindsight reference, and the
# training curves (Figs. 2 and 3).
#
#   bash benchmarks/reproduce.sh [RUNS_DIR] [OUT_DIR]
#
# Needs `pip install -e ".[hindsight]"`. On a 2-core CPU: 10 to 13 minutes per MACOPO
# run and 6 per MAPG run (two host devices), then per sweep (M = 10, M = 5) about 15
# minutes of hindsight solves (two processes) and 10 of policy evaluation. The FO expert is the shipped one (stage 1, cpu
# preset, 3,000 iterations with a cosine schedule, seed 0: 34 minutes beside another run); to
# train it again:
#   jaxvrp train --stage expert --preset cpu --lr-schedule cosine --seed 0 --iterations 3000 \
#     --model.embed-dim 32 --model.ff-dim 64 --out RUNS/cpu-expert
# (the cpu preset was width 32 then; it is width 64 since the study of RESULTS.md's last part)
# Every command continues where it stopped when run again (--resume; cached hindsight).
set -euo pipefail
RUNS=${1:-runs/reproduction}
OUT=${2:-benchmarks/results/reproduction}
mkdir -p "$RUNS" "$OUT"
for policy in k1 k2; do
  if [ "$policy" = k1 ]; then ranges=(--k1-range 1 9 --k2-range 50 50); else ranges=(--k1-range 9 9 --k2-range 10 50); fi
  for stage in macopo mapg; do
    out="$RUNS/cpu-$stage-$policy"
    expert=(); [ "$stage" = macopo ] && expert=(--expert cpu-expert)
    resume=(); [ -d "$out" ] && resume=(--resume)
    jaxvrp train --stage "$stage" --preset cpu --lr-schedule cosine --iterations 800 --seed 1 \
      --model.embed-dim 32 --model.ff-dim 64 \
      --num-devices 2 "${expert[@]}" "${ranges[@]}" --out "$out" "${resume[@]}"
  done
done
jaxvrp evaluate "$RUNS/cpu-macopo-k1" "$RUNS/cpu-mapg-k1" "$RUNS/cpu-macopo-k2" "$RUNS/cpu-mapg-k2" \
  cpu-macopo-k20 --label macopo-k1 mapg-k1 macopo-k2 mapg-k2 macopo-k2=20 --expert cpu-expert \
  --sizes 50 100 --instances 1000 --hindsight 0.3 1.0 --workers 2 --out "$OUT/sweep"
# The baselines with a smaller fleet (M = 5), where the view matters more:
jaxvrp evaluate "$RUNS/cpu-macopo-k1" "$RUNS/cpu-mapg-k1" "$RUNS/cpu-macopo-k2" "$RUNS/cpu-mapg-k2" \
  cpu-macopo-k20 --label macopo-k1 mapg-k1 macopo-k2 mapg-k2 macopo-k2=20 --expert cpu-expert \
  --sizes 50 100 --vehicles 5 --instances 1000 --hindsight 0.3 1.0 --workers 2 --out "$OUT/sweep-m5"
# Real instances (Solomon R101, RC101, shipped with the package: 100 customers, their own
# fleet of 25, deterministic travel):
jaxvrp evaluate "$RUNS/cpu-macopo-k2" "$RUNS/cpu-mapg-k2" --label macopo-k2 mapg-k2 \
  --expert cpu-expert --file R101 RC101 --num-vehicles 25 \
  --k2 10 20 40 100 --hindsight 5 --out "$OUT/solomon"
python benchmarks/summarise_reproduction.py "$OUT/sweep/sweep.json" "$OUT/sweep-m5/sweep.json" \
  > "$OUT/summary.md"
jaxvrp plot "$RUNS/cpu-macopo-k1" "$RUNS/cpu-mapg-k1" --out "$OUT/policy1"
jaxvrp plot "$RUNS/cpu-macopo-k2" "$RUNS/cpu-mapg-k2" --out "$OUT/policy2"
