#!/usr/bin/env bash
# Every GPU figure of docs/benchmarks.md in one go, on one GPU of a machine with the requirements installed:
#
#   POLICY=path/to/sac_hopper.npz OUT=gpu_report bash bench/gpu_report.sh
#
# 1. hopper datasets from the collector (random; "medium" from the SAC policy; "mixed": the policy with noise 0.3)
#    collected on the CPUs while the GPU runs the ReBRAC speed table (1, 5, 10 seeds; CORL's loop; unroll 1 and 4;
#    sweep members against seeds);
#    then, alone: kernels per ReBRAC update and per-leaf vs flat Adam (bench/profile_rebrac.py), and the LSTM
#    encoder's two schedules (bench/lstm_wavefront.py; world_model.lstm_schedule's default, auto, takes the
#    wavefront on a GPU: pass layers if this says the wavefront is slower there);
# 2. stage 1 on the three datasets (report.json: time, R^2 per horizon step);
# 3. MoReBRAC's wall-clock against ReBRAC and candidates vetted per second (bench/morebrac_speed.py);
# 4. per-dataset validation R^2 and filter pass rates (bench/vetting_report.py);
# 5. ReBRAC and MoReBRAC, 3 seeds each on the medium dataset (EPOCHS x 1000 updates), then the filter pass rates of
#    the trained MoReBRAC actor's rollouts.
# Timings run alone on the GPU; the two training runs of step 5 run one after the other. docs/benchmarks.md says
# which of these figures exist and which are still to be measured.
set -euo pipefail
: "${POLICY:?set POLICY to a SAC policy npz in the npz format of offrl.policies}"
OUT=${OUT:-gpu_report}; D=${DATA:-$OUT/data}; EPOCHS=${EPOCHS:-1000}; WM_MINUTES=${WM_MINUTES:-5}
mkdir -p "$OUT" "$D"
export PYTHONUNBUFFERED=1 WANDB_MODE=${WANDB_MODE:-disabled}
collect() { [ -f "$1" ] || python -W ignore -m offrl.collect --env hopper --out "$@"; }
( collect "$D/hopper_medium.hdf5" --policy "$POLICY" --steps 1000000 --workers 8
  collect "$D/hopper_random.hdf5" --policy random --steps 200000 --workers 4 --seed 1
  collect "$D/hopper_mixed.hdf5" --policy "$POLICY" --noise 0.3 --steps 300000 --workers 4 --seed 2 ) > "$OUT/collect.log" 2>&1 &
python bench/rebrac_speed.py --seeds 1 5 10 --unroll 1 4 --epochs 3 --baseline --sweep | tee "$OUT/bench_rebrac.md"
wait
python -W ignore bench/profile_rebrac.py --seeds 1 10 | tee "$OUT/profile_rebrac.md"
python -W ignore bench/lstm_wavefront.py | tee "$OUT/lstm_schedule.md"
WM=(--world_model.datasets "[]" --world_model.cache_dir "$OUT/world_models"
    --world_model.dataset_paths "[$D/hopper_random.hdf5,$D/hopper_medium.hdf5,$D/hopper_mixed.hdf5]"
    --world_model.time_limit_minutes "$WM_MINUTES")
RUN=(--config configs/hopper_medium.yaml --dataset_path "$D/hopper_medium.hdf5" --num_seeds 3 --output_dir "$OUT/runs")
python -W ignore -m world_model.train "${RUN[@]}" "${WM[@]}" | tee "$OUT/stage1.log"
python -W ignore bench/morebrac_speed.py "${RUN[@]}" "${WM[@]}" --rollouts 10000 100000 | tee "$OUT/bench_morebrac.md"
python -W ignore bench/vetting_report.py "${RUN[@]}" "${WM[@]}" | tee "$OUT/vetting_untrained.md"
python -W ignore algorithms/rebrac.py "${RUN[@]}" --num_epochs "$EPOCHS" --run_name rebrac
python -W ignore algorithms/morebrac.py "${RUN[@]}" "${WM[@]}" --num_epochs "$EPOCHS" --run_name morebrac
python -W ignore bench/vetting_report.py "${RUN[@]}" "${WM[@]}" --actor "$OUT/runs/morebrac/actor_seed0.npz" \
    | tee "$OUT/vetting_trained.md"
python -m experiments.tables main "$OUT/runs" --out "$OUT/tables"
python -m experiments.tables curves "$OUT/runs" --out "$OUT/tables"
