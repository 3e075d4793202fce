#!/usr/bin/env bash
# The study beyond the paper (benchmarks/RESULTS.md, "Where the room is"): training runs
# at the harder settings and on mixed sizes, then their evaluation. Each part can be run
# alone; every command continues where it stopped when run again (--resume).
#
#   bash benchmarks/scale_study.sh widths    # FO experts at N = 50, M = 5: width 32 / 64 / 128
#   bash benchmarks/scale_study.sh experts   # FO experts at N = 100, M = 10 and mixed sizes
#   bash benchmarks/scale_study.sh mixed     # MACOPO PO policy on mixed sizes (k2 ~ U(10, 50))
#   bash benchmarks/scale_study.sh pairs     # MACOPO / MAPG at k2 = 20, three seeds, two settings
#
# RUNS (default runs/scale) holds the run directories. On a 2-core CPU every run uses the
# two host devices (--num-devices 2); wall times are in each run's metrics.jsonl.
set -euo pipefail
RUNS=${RUNS:-runs/scale}
mkdir -p "$RUNS"

train() {  # train OUT ARGS...: a new run, or the one in OUT continued
  local out=$1
  shift
  local resume=()
  [ -f "$out/config.json" ] && resume=(--resume)
  jaxvrp train --preset cpu --lr-schedule cosine --num-devices 2 --no-progress "$@" \
    --out "$out" "${resume[@]}"
}

# One CPU budget for every width: the cpu preset's 3,000 iterations at width 32, and for a
# wider model the iterations it runs in the same time (3,000 x its measured training
# throughput / width 32's: 650, 460 and 220 instances/s at N = 50, M = 5 on this host).
widths() {
  train "$RUNS/expert-m5-d32" --stage expert --env.num-vehicles 5 --seed 0 --iterations 3000
  train "$RUNS/expert-m5-d64" --stage expert --env.num-vehicles 5 --seed 0 --iterations 2100 \
    --model.embed-dim 64 --model.ff-dim 128
  train "$RUNS/expert-m5-d128" --stage expert --env.num-vehicles 5 --seed 0 --iterations 1000 \
    --model.embed-dim 128 --model.ff-dim 256
}

case "${1:-}" in
  widths) widths ;;
  *)
    echo "usage: $0 widths" >&2
    exit 2
    ;;
esac
