#!/usr/bin/env bash
# The GPU check of --cuda and --compile, for a GPU machine that has Python 3.12 and PyTorch but no network:
#
#   benchmarks/gpu_check.sh download [DIR]   # here, with a network: the other dependencies as wheels, into DIR
#   benchmarks/gpu_check.sh [DIR]            # on the GPU machine: install them from DIR, print the speed table
#                                            # (benchmarks/gpu_sps.py), run the CUDA tests; about 7 minutes
#
# DIR defaults to .whl (ignored by git). The GPU machine needs numpy, scipy, pillow, tensorboard and pytest already
# (a PyTorch image has them); the wheels below are the rest of requirements.txt with what they need.
set -euo pipefail
cd "$(dirname "$0")/.."
WHEELS=(pettingzoo==1.28.0 mpe2==1.1.1 pygame-ce==2.5.8 gymnasium==1.4.0 farama-notifications==0.0.6
        tyro==1.0.17 docstring-parser==0.18.0 typeguard==4.7.0 typing-extensions==4.16.0)

if [ "${1:-}" = download ]; then
    platforms=()
    for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64; do
        platforms+=(--platform "$p")
    done
    python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        "${platforms[@]}" -d "${2:-.whl}" "${WHEELS[@]}"
    exit
fi

dir=${1:-.whl}
if ! ls "$dir"/*.whl >/dev/null 2>&1; then
    echo "error: no wheels in $dir; run 'benchmarks/gpu_check.sh download $dir' on a machine with a network" >&2
    exit 2
fi
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/gpu_check_site "$dir"/*.whl
export PYTHONPATH=/tmp/gpu_check_site${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
python3 -c "import torch, mpe2, tyro; assert torch.cuda.is_available(), 'no CUDA GPU'; print('torch', torch.__version__)"
start=$SECONDS
timeout 330 python3 benchmarks/gpu_sps.py --steps 1000 || echo "gpu_sps.py: exit $?"
echo "speed table: $((SECONDS - start)) s"
start=$SECONDS
# the CUDA tests and the GPU half of test_compile.py (its CPU half runs everywhere)
timeout 150 python3 -m pytest -q -rs -n 4 -p no:cacheprovider tests/test_cuda.py tests/test_compile.py -k "cuda" \
    || echo "CUDA tests: exit $?"
echo "CUDA tests: $((SECONDS - start)) s"
