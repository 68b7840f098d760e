#!/usr/bin/env bash
# One GPU session for the GPU benchmarks, each under its own time limit, every table
# written to $OUT (or ./gpu_out) as it is measured so that a run cut short keeps what it had.
#   BENCH=path/to/bench_xmls HAMNER=path/to/opensim_hamner2010_running bash benchmarks/gpu_suite.sh
# Limits per part (seconds): T_IDENT, T_ID, T_IK, T_CHECKS, T_MJX; sizes: IDENT_TRIALS, IDENT_FRAMES, ID_BATCHES,
# MJX_BATCHES, IK_SIZES, CHECK_BATCHES, MJX_VARIANTS.
set -u
out=${OUT:-gpu_out}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
BENCH=${BENCH:-../shared/bench}
HAMNER=${HAMNER:-../shared/data/opensim_hamner2010_running}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >"$out/gpu.txt" 2>&1
python3 -c "import jax; print(jax.__version__, jax.devices())" >>"$out/gpu.txt" 2>&1
cat "$out/gpu.txt"
timeout "${T_IDENT:-50}" python3 benchmarks/identification.py --model "$BENCH/human44.xml" \
    --trials ${IDENT_TRIALS:-64} --frames ${IDENT_FRAMES:-1000} --dtype float32 --step adam --steps 20 --repeat 2 2>&1 | tee "$out/identification.txt"
timeout "${T_ID:-50}" python3 benchmarks/inverse_dynamics.py --bench "$BENCH" --models human44 \
    --dtypes float32 --batches ${ID_BATCHES:-10000 1000000} --mjx-batches ${MJX_BATCHES:-10000} --repeats 3 --tau-only \
    --json-out "$out/id_gpu.json" 2>&1 | tee "$out/inverse_dynamics.txt"
timeout "${T_IK:-30}" python3 benchmarks/inverse_kinematics.py --data "$HAMNER" \
    --sizes ${IK_SIZES:-10000 100000} --dtype float32 --repeats 1 --no-opensim --no-trial 2>&1 \
    | tee "$out/inverse_kinematics.txt"
timeout "${T_CHECKS:-300}" python3 benchmarks/gpu_checks.py --bench "$BENCH" --batches ${CHECK_BATCHES:-1000000} \
    --limit 130 2>&1 | tee "$out/gpu_checks.txt"
timeout "${T_MJX:-300}" python3 benchmarks/mjx_contact.py --variants ${MJX_VARIANTS:-64 512} --duration 0.5 2>&1 \
    | tee "$out/mjx_contact.txt"
