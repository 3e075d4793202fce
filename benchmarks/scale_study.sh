#!/usr/bin/env bash
# The study beyond the paper (benchmarks/RESULTS.md, "Where the room is"): training runs
# at the harder settings and on mixed sizes, then their evaluation. Each part can be run
# alone; every command continues where it stopped when run again (--resume).
#
#   bash benchmarks/scale_study.sh widths       # FO experts at N = 50, M = 5: width 32 / 64 / 128
#   bash benchmarks/scale_study.sh experts      # FO experts at N = 100, M = 10 and on mixed sizes
#   bash benchmarks/scale_study.sh finetune     # the N = 50, M = 5 expert trained on at N = 100, M = 10
#   bash benchmarks/scale_study.sh mixed        # MACOPO PO policy on mixed sizes, k2 ~ U(10, 50)
#   bash benchmarks/scale_study.sh mixed1k      # both fine-tuned on mixed sizes up to N = 1,000
#   bash benchmarks/scale_study.sh transformer  # the transformer variant against fast, N = 20
#   bash benchmarks/scale_study.sh pairs [m5|n100]  # MACOPO / MAPG at k2 = 20, three seeds, two settings
#   bash benchmarks/scale_study.sh ablation     # MACOPO with beta1 held against the cross-entropy
#   bash benchmarks/scale_study.sh evaluate     # the study's sweeps (benchmarks/RESULTS.md); or
#     evaluate-main (experts and mixed runs: evaluate-settings, then evaluate-scale-up),
#     evaluate-mixed1k, evaluate-pairs [m5|n100], evaluate-ablation, evaluate-transformer alone
#   bash benchmarks/scale_study.sh all          # every part, in this order
#
# RUNS (default runs/scale) holds the run directories; EXPERT_M5, EXPERT_N100, EXPERT_MIXED
# and MACOPO_MIXED name other ones (a directory or a shipped name) for the parts that read
# them. On a 2-core CPU every run uses the two host devices (--num-devices 2); wall times
# are in each run's metrics.jsonl.
set -euo pipefail
RUNS=${RUNS:-runs/scale}
mkdir -p "$RUNS"
M5=${EXPERT_M5:-$RUNS/expert-m5-d64}
N100=${EXPERT_N100:-$RUNS/expert-n100-ft}
MIXED_EXPERT=${EXPERT_MIXED:-$RUNS/expert-mixed}
MIXED_MACOPO=${MACOPO_MIXED:-$RUNS/macopo-mixed-k2}

train() {  # train OUT ARGS...: a new run, or the one in OUT continued (the cpu preset)
  local out=$1
  shift
  local resume=()
  [ -f "$out/config.json" ] && resume=(--resume)
  jaxvrp train --preset cpu --lr-schedule cosine --num-devices 2 --no-progress "$@" \
    --out "$out" "${resume[@]}"
}

# One CPU budget for every width: the former cpu preset's 3,000 iterations at width 32, and
# for a wider model the iterations it runs in the same time (3,000 x its measured training
# throughput / width 32's: 650, 460 and 220 instances/s at N = 50, M = 5 on this host).
# Width 64 won; the cpu preset is now width 64 at 2,100 iterations.
widths() {
  train "$RUNS/expert-m5-d32" --stage expert --env.num-vehicles 5 --seed 0 --iterations 3000 \
    --model.embed-dim 32 --model.ff-dim 64
  train "$RUNS/expert-m5-d64" --stage expert --env.num-vehicles 5 --seed 0 --iterations 2100 \
    --model.embed-dim 64 --model.ff-dim 128
  train "$RUNS/expert-m5-d128" --stage expert --env.num-vehicles 5 --seed 0 --iterations 1000 \
    --model.embed-dim 128 --model.ff-dim 256
}

# Every later run: the cpu preset (width 64; 2,100 iterations for an expert).
MIXED=(--env.num-customers 100 --env.num-vehicles 25 --env.num-customers-range 20 100
  --env.num-vehicles-range 3 25)

experts() {  # expert-n100 was cpu-expert-n100 until the fine-tune below replaced it
  train "$RUNS/expert-n100" --stage expert --env.num-customers 100 --env.num-vehicles 10 --seed 0
  train "$RUNS/expert-mixed" --stage expert "${MIXED[@]}" --seed 0
}

# The shipped N = 50, M = 5 expert (cpu-expert-m5, the widths' d64 run) trained on at N = 100,
# M = 10 for 400 iterations at a smaller step: above expert-n100 (trained there from scratch
# for 2,100 iterations) on the study's instances, so shipped as cpu-expert-n100
# (benchmarks/finetune.py measures the same run against its source and the rolling horizon).
finetune() {
  train "$RUNS/expert-n100-ft" --stage expert --env.num-customers 100 --env.num-vehicles 10 \
    --init-from cpu-expert-m5 --iterations 400 --learning-rate 3e-4 --seed 7
}

# k1 = M-1 of each instance (clamped), k2 ~ U(10, 50) clamped to its n. MACOPO plays the
# expert beside the policy: 62 instances/s here, so 500 x 256 instances take about 35 min.
mixed() {
  train "$RUNS/macopo-mixed-k2" --stage macopo --expert "$RUNS/expert-mixed" "${MIXED[@]}" \
    --k1-range 24 24 --k2-range 10 50 --seed 1 --iterations 500
}

# Mixed sizes up to 1,000 customers (buffers 1,000 / 250): n ~ U(20, 1000), the fleet
# m = round(r n) with r ~ U(0.05, 0.25) (M from n/20 to n/4). Both runs start from the
# mixed runs above, shipped as cpu-mixed-expert and cpu-mixed-macopo-k2 (trained on
# n <= 100), and continue at batch 32 with a smaller, decaying step: an instance of
# these costs about 40 times one at N = 50 on this CPU (benchmarks/size_costs.py), so
# training from scratch does not fit a CPU budget. k1 ~ U(1, 24) and k2 ~ U(10, 50),
# each clamped to the instance. The critic predicts R / 100 (returns reach several
# hundred here): at the preset's R / 10 the value error (about 365 in the first chunk)
# drowned the policy gradient under the global-norm clipping.
MIXED1K=(--env.num-customers 1000 --env.num-vehicles 250 --env.num-customers-range 20 1000
  --env.fleet-ratio-range 0.05 0.25 --batch-size 32 --learning-rate 3e-4 --return-scale 100
  --chunk-iterations 5 --checkpoint-every 2)

mixed1k() {
  train "$RUNS/expert-mixed1k" --stage expert "${MIXED1K[@]}" --init-from cpu-mixed-expert \
    --seed 0 --iterations "${EXPERT_ITERATIONS:-250}"
  train "$RUNS/macopo-mixed1k-k2" --stage macopo --expert "$RUNS/expert-mixed1k" "${MIXED1K[@]}" \
    --init-from cpu-mixed-macopo-k2 --k1-range 1 24 --k2-range 10 50 --seed 1 \
    --iterations "${MACOPO_ITERATIONS:-250}"
}

# The same budget in instances for both variants at N = 20, M = 4: 400 x 256 = 102k
# (the transformer trains at 80 instances/s on 2 cores, a tenth of fast's pace); and fast
# at 1,500 iterations, to show where the curve goes.
transformer() {
  local small=(--stage expert --env.num-customers 20 --env.num-vehicles 4 --seed 0)
  train "$RUNS/small-fast" "${small[@]}" --model.variant fast --iterations 400
  train "$RUNS/small-transformer" "${small[@]}" --model.variant transformer --iterations 400
  train "$RUNS/small-fast-long" "${small[@]}" --model.variant fast --iterations 1500
}

# The pairs and the ablation at N = 50, M = 5: 400 x 256 = 102k instances per run (the
# reproduction's curves at N = 50, M = 10 flatten after 25k; MACOPO trains at 460
# instances/s there, 4 min a run). At N = 100, M = 10, 200 x 256 = 51k instances per run
# (the instances cost 2 to 4 times more; the six runs fit one hour of the 2-core host).
pairs() {  # MACOPO against MAPG at k2 = 20 (k1 = M-1) where the view costs the most
  local settings=("$@")
  [ ${#settings[@]} -eq 0 ] && settings=(m5 n100)
  for setting in "${settings[@]}"; do
    if [ "$setting" = m5 ]; then
      env=(--env.num-customers 50 --env.num-vehicles 5 --k1-range 4 4); expert="$M5"
      iterations=400
    else
      env=(--env.num-customers 100 --env.num-vehicles 10 --k1-range 9 9)
      expert="$N100"
      iterations=200
    fi
    for seed in 1 2 3; do
      train "$RUNS/macopo-$setting-k20-s$seed" --stage macopo --expert "$expert" "${env[@]}" \
        --k2-range 20 20 --seed "$seed" --iterations "$iterations"
      train "$RUNS/mapg-$setting-k20-s$seed" --stage mapg "${env[@]}" --k2-range 20 20 \
        --seed "$seed" --iterations "$iterations"
    done
  done
}

ablation() {  # the literal eq. 19: beta1 held against H(mu~ || pi) instead of KL
  for seed in 1 2 3; do
    train "$RUNS/macopo-ce-m5-k20-s$seed" --stage macopo --expert "$M5" \
      --env.num-customers 50 --env.num-vehicles 5 --k1-range 4 4 --k2-range 20 20 \
      --divergence cross_entropy --seed "$seed" --iterations 400
  done
}

OUT=${OUT:-benchmarks/results/scale}

evaluate_main() {  # needs the experts and the mixed runs
  evaluate_settings
  evaluate_scale_up
}

evaluate_settings() {  # the four settings, the rolling horizon beside, Solomon
  local mixed=$MIXED_EXPERT macopo=$MIXED_MACOPO
  local runs=(cpu-expert "$M5" "$N100" "$mixed" "$macopo")
  local labels=(fo-n50-m10 fo-n50-m5 fo-n100-m10 fo-mixed macopo-mixed)
  local common=(--label "${labels[@]}" --expert "$mixed" --views 99:100 99:20 --workers 2)
  # Every policy at the four settings, 1,000 fixed instances: the full view and k2 = 20.
  # The hindsight reference on these instances (seed 12345) is the reproduction's
  # (benchmarks/results/reproduction/sweep and sweep-m5, 0.3 / 1.0 s); the rolling sweeps
  # below have it on their 200.
  for m in 5 10; do
    jaxvrp evaluate "${runs[@]}" "${common[@]}" --sizes 50 100 --vehicles "$m" \
      --instances 1000 --out "$OUT/main-m$m"
  done
  # The rolling-horizon baseline (0.02 s per re-plan) on 200 of them, with every policy.
  for m in 5 10; do
    jaxvrp evaluate "${runs[@]}" "${common[@]}" --sizes 50 100 --vehicles "$m" \
      --instances 200 --hindsight 0.3 1.0 --rolling-horizon 0.02 --rolling-k2 20 \
      --out "$OUT/rolling-m$m"
  done
  # Solomon R101 and RC101 (shipped) with 25 vehicles (deterministic travel).
  jaxvrp evaluate "${runs[@]}" --label "${labels[@]}" --expert "$mixed" \
    --file R101 RC101 --num-vehicles 25 --views 24:100 24:20 \
    --hindsight 5 --rolling-horizon 0.05 --rolling-k2 20 --workers 2 --out "$OUT/solomon"
}

evaluate_scale_up() {
  local mixed=$MIXED_EXPERT macopo=$MIXED_MACOPO
  # The scale-up: the mixed-size PO policy (k2 = 20) and FO expert at N = 200, 500, 1,000.
  jaxvrp evaluate "$macopo" --label macopo-mixed --expert "$mixed" \
    --sizes 200 500 --vehicles 40 100 --views 24:20 9:20 --instances 100 --hindsight 5 10 \
    --workers 2 --out "$OUT/scale-up"
  jaxvrp evaluate "$macopo" --label macopo-mixed --expert "$mixed" \
    --sizes 1000 --vehicles 200 --views 24:20 9:20 --instances 100 --out "$OUT/scale-up-1000"
  # The FO expert against the rules with its full view (k1 = M-1, k2 = N), same instances.
  jaxvrp evaluate "$mixed" --label fo-mixed --expert "$mixed" \
    --sizes 200 500 1000 --vehicles 40 100 200 --views 999:1000 --instances 100 \
    --out "$OUT/scale-up-fo"
}

evaluate_mixed1k() {  # needs the mixed1k runs; the shipped policies play with the guard on
  # Every shipped policy and the two mixed1k runs at N = 50, M = 10 (1,000 instances):
  # the check that the depot guard and the fine-tuning cost nothing at the training size.
  local shipped=(cpu-expert cpu-macopo-k1 cpu-macopo-k2 cpu-macopo-k20 cpu-mapg-k1 cpu-mapg-k2
    cpu-expert-m5 cpu-expert-n100 cpu-mixed-expert cpu-mixed-macopo-k2)
  jaxvrp evaluate "${shipped[@]}" "$RUNS/expert-mixed1k" "$RUNS/macopo-mixed1k-k2" \
    --label "${shipped[@]}" fo-mixed1k macopo-mixed1k --expert cpu-mixed-expert \
    --sizes 50 --vehicles 10 --views 9:20 9:50 --instances 1000 --workers 2 \
    --out "$OUT/mixed1k-n50"
  # The retirement table and the scale-up against the rule, guard off and on.
  python benchmarks/scale_retirement.py "$RUNS/macopo-mixed1k-k2" "$RUNS/expert-mixed1k" \
    --sizes 50:10 100:20 200:40 500:100 1000:200 --instances 100 --guard both \
    --out "$OUT/retirement-mixed1k"
}

evaluate_pairs() {  # needs the pairs; evaluate-pairs [m5|n100]
  local settings=("$@")
  [ ${#settings[@]} -eq 0 ] && settings=(m5 n100)
  # MACOPO against MAPG at k2 = 20, three seeds each, on the setting's 1,000 instances.
  for setting in "${settings[@]}"; do
    local runs=()
    for seed in 1 2 3; do
      runs+=("$RUNS/macopo-$setting-k20-s$seed" "$RUNS/mapg-$setting-k20-s$seed")
    done
    local labels=()
    for r in "${runs[@]}"; do labels+=("$(basename "$r")"); done
    if [ "$setting" = m5 ]; then
      jaxvrp evaluate "${runs[@]}" --label "${labels[@]}" --expert "$M5" --sizes 50 --vehicles 5 \
        --views 4:20 4:50 --instances 1000 --out "$OUT/pairs-m5"
    else
      jaxvrp evaluate "${runs[@]}" --label "${labels[@]}" --expert "$N100" \
        --sizes 100 --vehicles 10 --views 9:20 9:100 --instances 1000 \
        --out "$OUT/pairs-n100"
    fi
  done
}

evaluate_ablation() {  # the cross-entropy runs beside today's MACOPO, the same instances
  local runs=() labels=()
  for seed in 1 2 3; do
    runs+=("$RUNS/macopo-ce-m5-k20-s$seed" "$RUNS/macopo-m5-k20-s$seed")
  done
  for r in "${runs[@]}"; do labels+=("$(basename "$r")"); done
  jaxvrp evaluate "${runs[@]}" --label "${labels[@]}" --expert "$M5" \
    --sizes 50 --vehicles 5 --views 4:20 4:50 --instances 1000 --out "$OUT/ablation-m5"
}

evaluate_transformer() {
  # The transformer variant against fast at N = 20, M = 4 (their greedy rewards after the
  # same 102k instances; fast after 384k beside), with the hindsight reference (0.3 s).
  jaxvrp evaluate "$RUNS/small-transformer" "$RUNS/small-fast" "$RUNS/small-fast-long" \
    --label transformer fast fast-long --expert "$RUNS/small-fast-long" --sizes 20 \
    --vehicles 4 --views 3:20 --instances 1000 --hindsight 0.3 --workers 2 \
    --out "$OUT/transformer"
}

case "${1:-}" in
  widths) widths ;;
  experts) experts ;;
  finetune) finetune ;;
  mixed) mixed ;;
  mixed1k) mixed1k ;;
  transformer) transformer ;;
  pairs) shift; pairs "$@" ;;
  ablation) ablation ;;
  evaluate) evaluate_main; evaluate_mixed1k; evaluate_pairs; evaluate_ablation; evaluate_transformer ;;
  evaluate-main) evaluate_main ;;
  evaluate-settings) evaluate_settings ;;
  evaluate-scale-up) evaluate_scale_up ;;
  evaluate-mixed1k) evaluate_mixed1k ;;
  evaluate-pairs) shift; evaluate_pairs "$@" ;;
  evaluate-ablation) evaluate_ablation ;;
  evaluate-transformer) evaluate_transformer ;;
  all)
    widths; experts; finetune; mixed; mixed1k; transformer; pairs; ablation
    evaluate_main; evaluate_mixed1k; evaluate_pairs; evaluate_ablation; evaluate_transformer
    ;;
  *)
    echo "usage: $0 widths|experts|finetune|mixed|mixed1k|transformer|pairs|ablation|evaluate[-main|-settings|-scale-up|-mixed1k|-pairs|-ablation|-transformer]|all" >&2
    exit 2
    ;;
esac
