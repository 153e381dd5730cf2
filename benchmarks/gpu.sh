#!/usr/bin/env bash
# The batched JAX backend on a GPU: Task 2 movement 1 at 1024 and 4096 lanes (benchmarks/throughput.py),
# then the first cases again on the CPU, and the agreement of the two. One prepared run (<= 8 minutes).
#
#   benchmarks/gpu.sh                    # on a machine with an NVIDIA GPU
#   GPU_INSTALL=0 GPU_BATCHES="1 2" CPU_CASES=1 PYTHON=.venv/bin/python benchmarks/gpu.sh   # a dry run (any machine)
#
# JAX with CUDA: the one installed (if it sees a GPU), else `pip install "jax[cuda12]"` (needs the
# network; with none, put the wheels in .whl/ and they are installed from there). jaxplan itself is
# installed without its dependencies where they are present already (PYTHONPATH=/tmp/site for any
# carried wheels). The IPOPT backend's rate is measured where cyipopt imports, on this machine's CPU;
# where it does not (the GPU image has no IPOPT), compare with the IPOPT backend's rate in the README.
# Dry run here on 2026-12-17 with this IPM (GPU_INSTALL=0 GPU_BATCHES="1 2" CPU_CASES=1, CPU, 56 s): exit 0, the two row
# sets agree (same optimum, P1b objectives 1.9e-14 apart; 1.4e-14 on 2026-12-16 with the previous IPM); again on
# 2026-12-18 with the least-distance steps in JAX (session 22): exit 0, same optimum, 2.1e-15 apart.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
GPU_BATCHES=${GPU_BATCHES:-"1024 4096"}
CPU_CASES=${CPU_CASES:-8}
OUT=${OUT:-out/gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1

if [ -d .whl ] && ls .whl/*.whl >/dev/null 2>&1; then
  $PY -m pip install -q --no-index --no-deps --no-compile --target /tmp/site --upgrade .whl/*.whl && \
    export PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH}
fi
if [ "${GPU_INSTALL:-1}" != 0 ] && \
   ! $PY -c "import jax, sys; sys.exit(0 if jax.devices()[0].platform == 'gpu' else 1)" 2>/dev/null; then
  echo "no GPU visible to the installed JAX: installing jax[cuda12]"
  $PY -m pip install -q "jax[cuda12]" || echo "jax[cuda12] could not be installed; running on what JAX sees"
fi
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
$PY - <<'EOF'
import jax
d = jax.devices()[0]
print(f"jax {jax.__version__}; device: {d.platform} {getattr(d, 'device_kind', '')}")
EOF
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

# the GPU run: the JAX backend at each batch (IPOPT's CPU rate beside it when cyipopt imports)
$PY benchmarks/throughput.py --batches $GPU_BATCHES --ipopt-cases "$CPU_CASES" --rows "$OUT/gpu.json" \
  2>&1 | tee "$OUT/gpu.txt"
# the same first cases with JAX on the CPU: agreement of the rows
JAX_PLATFORMS=cpu $PY benchmarks/throughput.py --batches "$CPU_CASES" --ipopt-cases 0 --rows "$OUT/cpu.json" \
  2>&1 | tee "$OUT/cpu.txt"
$PY benchmarks/throughput.py --compare "$OUT/gpu.json" "$OUT/cpu.json" 2>&1 | tee "$OUT/agreement.txt"
