#!/usr/bin/env bash
# Example SLURM job: stage 2 (MACOPO) of the paper preset over 2 nodes x 4 GPUs, one
# process per GPU. jax.distributed finds the coordinator, the process count and each
# process's id from SLURM's variables (`--distributed`); every process runs the same
# command and holds its own GPU's share of the batch; only process 0 writes the run
# directory (config, metrics, TensorBoard, the progress bar), and checkpoints go through
# orbax's multi-host save. --out must be on a file system every node sees.
#
#   sbatch scripts/slurm_train.sh
#
#SBATCH --job-name=jaxvrp-macopo
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=8
#SBATCH --time=24:00:00
#SBATCH --output=jaxvrp-%j.log
set -euo pipefail

RUN=${RUN:-$PWD/runs/macopo-paper}
EXPERT=${EXPERT:-$PWD/runs/expert-paper}

# Every task sees the node's 4 GPUs (--gpus-per-node, not --gpus-per-task: jax gives
# task i of a node its GPU SLURM_LOCALID). 8 devices x 64 episodes = the paper's batch
# of 512. --resume continues the run a previous job left, or starts it.
srun jaxvrp train --stage macopo --preset paper --expert "$EXPERT" --out "$RUN" \
  --distributed --per-device-batch 64 --no-progress --resume
