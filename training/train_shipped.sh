#!/usr/bin/env bash
# Train the TrajNet shipped as python/ddso/models/trajnet.onnx, on a CPU, in resumable chunks.
#
#   training/train_shipped.sh              # render the data if needed, train chunk after chunk, export
#   CHUNKS=1 training/train_shipped.sh     # one ~1 h chunk, then stop (run again to continue)
#
# What it does:
#   1. python -m training.make_dataset "$DATA": 64 synthetic sequences (150-300 frames, seeds
#      1000+, both scene kinds, winding roads, exposure drift/jumps, vignetting, noise; rendered at
#      640x192 or 480x360 and stored 2x downscaled) + links to the real sequences of ../shared/data
#      (KITTI raw x2, 7-Scenes) for training; 4 held-out synthetic sequences (seeds 500+) and
#      kitti00-0000-0159 for validation. Skips whatever already exists (~15-25 min the first time
#      with 2 jobs).
#   2. python -m training.train in chunks of $CHUNK_MINUTES (default 60) with --resume, through
#      the learning-rate stages of $SCHEDULE ("iterations:lr" ..., default 2e-4 to 9000, 5e-5 to
#      12200, 2e-5 to 14000); checkpoints under $RUN/checkpoints (runs/ is gitignored), metrics in
#      $RUN/metrics.csv, held-out t_err/r_err in $RUN/validation.csv every 1000 iterations.
#   3. python -m training.export "$RUN/checkpoints/last.pt" python/ddso/models/trajnet.onnx
#
# Size and budget (a 2-core CPU): 64x208 input, the canonical camera with focal_fraction 0.6
# (KITTI's gray camera maps almost exactly onto it); batch 8 (the paper's); Adam 2e-4, beta1 0.9;
# the paper's loss weights (alpha = beta = gamma = 0.5, delta1 = 0.85). DepthNet at half width
# (--depth-width 0.5): DepthNet is ~85% of a step's time at full ResNet-18 width, and half width
# gives ~2.2x more iterations in the same hours; TrajNet is the paper's architecture unchanged.
# Measured (2-core machine, batch 8, full step with data, losses and Adam), seconds/iteration:
#   64x208, DepthNet x0.5: 0.82 (1 thread), 0.46 (2 threads)  -> 14000 it ~ 1.8-3.2 h + overhead
#   64x208, DepthNet x1.0: 1.79 (1 thread), 1.24 (2 threads)
#   96x320, DepthNet x0.5: 2.16 (1 thread)                      -> too few iterations in 3-4 h
# THREADS=2 assumes the CPU is otherwise idle: when another process keeps one core busy, two
# spinning OpenMP threads slow a step ~10-20x (8-12 s/it). On a shared machine use THREADS=1
# (0.87 s/it with a core busy); OMP_WAIT_POLICY=PASSIVE is no faster than 1 thread when idle.
set -euo pipefail
cd "$(dirname "$0")/.."

DATA=${DATA:-runs/dataset}
RUN=${RUN:-runs/shipped}
SCHEDULE=${SCHEDULE:-"9000:2e-4 12200:5e-5 14000:2e-5"}
CHUNK_MINUTES=${CHUNK_MINUTES:-60}
CHUNKS=${CHUNKS:-0}              # 0: until done
THREADS=${THREADS:-2}            # 1 on a CPU shared with other jobs (see above)
JOBS=${JOBS:-2}                  # make_dataset: sequences rendered in parallel
PYTHON=${PYTHON:-python}
OUT_MODEL=${OUT_MODEL:-python/ddso/models/trajnet.onnx}

# shellcheck disable=SC2086  # DATASET_ARGS is a list of extra options
$PYTHON -m training.make_dataset "$DATA" --jobs "$JOBS" ${DATASET_ARGS:-}

# The learning-rate schedule: "iterations:lr" stages, each trained (in chunks) until the run's
# total reaches its iteration count. Lowering the rate once the held-out errors stop falling gave
# 5-15 % lower rotation and direction errors on every unseen sequence (README, "The shipped TrajNet").
for stage in $SCHEDULE; do
    until_it=${stage%%:*}
    lr=${stage##*:}
    chunk=0
    while :; do
        $PYTHON -m training.train \
            --data "$DATA/train" --val "$DATA/val" \
            --height 64 --width 208 --focal-fraction 0.6 --padding edge \
            --batch-size 8 --lr "$lr" --beta1 0.9 --seed 0 \
            --alpha 0.5 --beta 0.5 --gamma 0.5 --delta 0.85 --num-scales 4 \
            --depth-width 0.5 \
            --iterations "$until_it" --max-minutes "$CHUNK_MINUTES" --resume \
            --val-every 1000 --checkpoint-every 250 --snapshot-every 1000 \
            --threads "$THREADS" --out "$RUN"
        finished=$($PYTHON -c "import json,sys; print(json.load(open(sys.argv[1]))['finished'])" "$RUN/summary.json")
        chunk=$((chunk + 1))
        if [ "$finished" = "True" ]; then
            break
        fi
        if [ "$CHUNKS" -gt 0 ] && [ "$chunk" -ge "$CHUNKS" ]; then
            echo "stopped after $chunk chunk(s) of stage $stage; run $0 again to continue"
            exit 0
        fi
    done
done

$PYTHON -m training.export "$RUN/checkpoints/last.pt" "$OUT_MODEL"
echo "exported $OUT_MODEL; held-out metrics: $RUN/validation.csv"
