#!/usr/bin/env bash
# The GPU checks in one prepared run, for a lent CUDA machine (the `device` tool), within
# its 15 minutes of device time. Writes at most 8 files into $OUT (default benchmarks/results/gpu):
#
#   gpu.txt                 the card, its memory and driver (nvidia-smi)
#   test_cuda.txt           python -m pytest tests/test_cuda.py (the pipeline on CUDA vs the CPU)
#   sampler_cuda_65536.json guided / unguided trajectories per second at n = 65,536 (target >= 100k/s
#   sampler_cuda_65536.txt  guided on one H100), k-diffusion + reference network beside ours, and
#                           the same with DiffusionConfig(autocast="bfloat16") (rows *_bf16)
#   sampler_cuda_1000.json  the CPU benchmark's shape (n = 1000) on the GPU
#   suite.txt               the whole test suite on that machine (CPU tests and the CUDA ones)
#
# The GPU image has PyTorch but not TorchRL, tensordict, PettingZoo or k-diffusion, and reaches no
# package index. Download their wheels here first (Python 3.12 there), into an ignored folder:
#
#   echo /.whl/ >> .git/info/exclude
#   python -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#       --platform manylinux_2_28_x86_64 --platform any -d .whl torchrl==0.15.0 tensordict==0.15.7 \
#       pyvers hoptorch pettingzoo==1.27.0 gymnasium==1.4.0 farama-notifications k-diffusion==0.1.1
#
# (5.5 MB; MuJoCo and gymnasium-robotics are left out: 45 MB more, which tests/test_cuda.py and the
# sampler benchmark do not need, so the suite's MaMuJoCo tests fail there unless they are added:
# mujoco==4.0.1 mujoco-core mujoco-studio glfw pyopengl gymnasium-robotics==1.4.2) and run, with the
# device tool: command `bash benchmarks/device_check.sh`, carry [".whl"], about 10 minutes.
set -uo pipefail
OUT=${OUT:-benchmarks/results/gpu}
mkdir -p "$OUT"
PY=${PYTHON:-python3}
if [ -d .whl ]; then
    $PY -m pip install -q --no-deps --no-index .whl/*.whl
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
$PY -c "import torch, torchrl, tensordict; print('torch', torch.__version__, 'torchrl', torchrl.__version__,
 'tensordict', tensordict.__version__, 'cuda', torch.cuda.is_available())" | tee -a "$OUT/gpu.txt"

$PY -m pytest -q -p no:cacheprovider tests/test_cuda.py 2>&1 | tee "$OUT/test_cuda.txt"
$PY benchmarks/sampler.py --device cuda --n 65536 --repeats 3 --autocast bfloat16 --out "$OUT/sampler_cuda_65536.json" 2>&1 \
    | tee "$OUT/sampler_cuda_65536.txt"
$PY benchmarks/sampler.py --device cuda --n 1000 --repeats 5 --out "$OUT/sampler_cuda_1000.json" 2>&1 | tail -25
timeout 240 $PY -m pytest -q -p no:cacheprovider tests 2>&1 | tail -40 > "$OUT/suite.txt"
tail -5 "$OUT/suite.txt"
