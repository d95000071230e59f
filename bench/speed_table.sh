#!/usr/bin/env bash
# The speed figures of docs/benchmarks.md from one command on one GPU, each step under a time limit, one
# markdown file per step:
#
#   CORL_SCRIPT=.corl/rebrac.py DATA=data/hopper_random.hdf5 OUT=speed_table bash bench/speed_table.sh
#
# Steps, in the order of what matters most when GPU time is short (SKIP="name ..." leaves steps out):
#   corl            bench/corl_processes.py: CORL's own ReBRAC as 1, 10, 30 processes, ours at N seeds after each N
#                   (needs CORL_SCRIPT, CORL's algorithms/offline/rebrac.py; see that bench's docstring)
#   rebrac_speed    bench/rebrac_speed.py --sweep: seeds and sweep members
#   morebrac_speed  bench/morebrac_speed.py: MoReBRAC's hybrid epochs against ReBRAC's, sensitivity scopes window
#                   and last (needs DATA, a D4RL-format hopper file; its stage 1 is a short one, cached in OUT/wm)
#   morebrac_parts  bench/morebrac_speed.py --breakdown: a round step's vetting checks, buffer writes and a ReBRAC
#                   update timed apart (one seed, fresh weights, no data): where a hybrid epoch's time goes
#   morebrac_memory bench/morebrac_speed.py --memory: a synthesis round's memory per seed at perturbation batches
#                   0 (all at once), 5 (the default) and 2, which bounds the seeds that fit on the card
#   mjx_speed       bench/mjx_speed.py: evaluation (3 seeds x 10 episodes) and a 1M-step collection, Gymnasium
#                   against MJX (needs gymnasium, mujoco and mujoco-mjx installed)
# Smaller runs for a shorter time budget: SEEDS (rebrac_speed's seed counts, default "1 10 30"), CORL_PROCS
# (its process counts, default "1 10 30") and CORL_EPOCHS (its --epochs per process, default 6; the first two are not timed).
# OUT/progress says when each step started and its exit status (124: it hit its limit); OUT/DONE marks the end.
# TOY=1 runs every step at toy sizes, which checks the script on a CPU in a few minutes; its figures mean nothing.
set -u
OUT=${OUT:-speed_table}; mkdir -p "$OUT"
# Run from the repository root; the checkout itself is importable, installed or not (the GPU machines have no install).
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 WANDB_MODE=${WANDB_MODE:-disabled}
SEEDS=${SEEDS:-1 10 30}
step() {
  local name=$1 limit=$2; shift 2
  case " ${SKIP:-} " in *" $name "*) return ;; esac
  echo "== $name $(date -u +%T)" >> "$OUT/progress"
  timeout "$limit" "$@" > "$OUT/$name.md" 2>&1
  echo "   rc=$? $(date -u +%T)" >> "$OUT/progress"
}
need() { [ -n "${!1:-}" ] || { echo "   $2: skipped, $1 is not set" >> "$OUT/progress"; SKIP="${SKIP:-} $2"; }; }
need CORL_SCRIPT corl
need DATA morebrac_speed
(git rev-parse HEAD; nvidia-smi; python -c "import jax; print(jax.__version__, jax.devices())") > "$OUT/machine.txt" 2>&1
date -u +%FT%TZ > "$OUT/start"
WM=(--world_model.datasets "[]" --world_model.dataset_paths "[${DATA:-}]" --world_model.cache_dir "$OUT/wm")
MB=(--config configs/hopper_medium.yaml --dataset_path "${DATA:-}" "${WM[@]}")
if [ -n "${TOY:-}" ]; then
  step corl 420 python -W ignore bench/corl_processes.py --corl_script "${CORL_SCRIPT:-}" --processes 1 2 --epochs 3 \
    --updates 6 --size 5000 --ours --out "$OUT/corl_logs"
  step rebrac_speed 300 python -W ignore bench/rebrac_speed.py --seeds 1 2 --epochs 1 --updates 2 --size 5000 \
    --batch_size 64 --sweep
  step morebrac_speed 300 python -W ignore bench/morebrac_speed.py "${MB[@]}" --world_model.max_epochs 1 \
    --world_model.steps_per_epoch 5 --world_model.vae_steps 5 --world_model.lstm_layers 2 --epochs 1 --rollouts 100 \
    --updates_per_epoch 10 --morebrac.rollouts 100 --morebrac.synth_every 10
  step morebrac_parts 180 python -W ignore bench/morebrac_speed.py --breakdown --env hopper --morebrac.rollouts 100 \
    --world_model.lstm_layers 2 --updates_per_epoch 10 --morebrac.synth_every 10 --repeats 2
  step morebrac_memory 120 python -W ignore bench/morebrac_speed.py --memory 0 5 --env hopper --morebrac.rollouts 100
  step mjx_speed 240 python -W ignore bench/mjx_speed.py --seeds 1 --episodes 2 --collect_steps 2000 --workers 2
else
  step corl 420 python -W ignore bench/corl_processes.py --corl_script "${CORL_SCRIPT:-}" --processes ${CORL_PROCS:-1 10 30} \
    --epochs "${CORL_EPOCHS:-6}" --ours --out "$OUT/corl_logs"
  step rebrac_speed 240 python -W ignore bench/rebrac_speed.py --seeds $SEEDS --epochs 2 --sweep
  step morebrac_speed 270 python -W ignore bench/morebrac_speed.py "${MB[@]}" --world_model.max_epochs 2 \
    --world_model.steps_per_epoch 300 --world_model.vae_steps 2000 --epochs 3 --rollouts 10000 50000
  step morebrac_parts 150 python -W ignore bench/morebrac_speed.py --breakdown --env hopper
  step morebrac_memory 120 python -W ignore bench/morebrac_speed.py --memory 0 5 2 --env hopper
  step mjx_speed 300 python -W ignore bench/mjx_speed.py --collect_steps 1000000 --workers 16 --mjx_workers 1000
fi
date -u +%FT%TZ > "$OUT/DONE"
