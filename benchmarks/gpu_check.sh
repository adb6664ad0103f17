#!/usr/bin/env bash
# The GPU check of --cuda and --compile, for a GPU machine that has Python 3.12 and PyTorch but no network:
#
#   benchmarks/gpu_check.sh download [DIR]   # here, with a network: the other dependencies as wheels, into DIR
#   benchmarks/gpu_check.sh [DIR]            # on the GPU machine: install them from DIR, print the speed table
#                                            # (benchmarks/gpu_sps.py), run the CUDA tests; about 8 minutes
#
# DIR defaults to .whl (ignored by git: bring it along with the repository). The GPU machine needs numpy, scipy,
# pillow, tensorboard, pytest and pytest-xdist already (PyTorch images have them); the wheels are the rest of
# requirements.txt with what those need (PYVER=3.11 download: for another Python). With GPU_CHECK_OUT=FOLDER the log
# and the table are written there too.
set -euo pipefail
cd "$(dirname "$0")/.."
WHEELS=(pettingzoo==1.28.0 mpe2==1.1.1 pygame-ce==2.5.8 gymnasium==1.4.0 farama-notifications==0.0.6
        tyro==1.0.17 docstring-parser==0.18.0 typeguard==4.7.0 typing-extensions==4.16.0)

if [ "${1:-}" = download ]; then
    platforms=()
    for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64; do
        platforms+=(--platform "$p")
    done
    python3 -m pip download --no-deps --only-binary=:all: --python-version "${PYVER:-3.12}" --implementation cp \
        "${platforms[@]}" -d "${2:-.whl}" "${WHEELS[@]}"
    exit
fi

dir=${1:-.whl}
out=${GPU_CHECK_OUT:-$(mktemp -d)}
if ! ls "$dir"/*.whl >/dev/null 2>&1; then
    echo "error: no wheels in $dir; run 'benchmarks/gpu_check.sh download $dir' on a machine with a network" >&2
    exit 2
fi
exec > >(tee "$out/gpu_check.log") 2>&1
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/gpu_check_site \
    "$dir"/*.whl
export PYTHONPATH=/tmp/gpu_check_site${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
echo "C compiler (inductor's CPU code, Triton's launcher): $(command -v gcc || command -v cc || echo none)"
for module in torch.utils.tensorboard mpe2 tyro scipy PIL pytest xdist; do
    python3 -c "import $module" 2>/dev/null || echo "missing: $module"
done
python3 -c "import torch; assert torch.cuda.is_available(), 'no CUDA GPU'; print('torch', torch.__version__)"

start=$SECONDS
timeout 360 python3 benchmarks/gpu_sps.py --steps 1000 --write "$out/gpu_sps.md" || echo "gpu_sps.py: exit $?"
echo "speed table: $((SECONDS - start)) s"
start=$SECONDS
# the CUDA tests and the GPU half of test_compile.py (its CPU half runs everywhere); one line per test
timeout 150 python3 -m pytest -v --tb=line -p no:cacheprovider -n 8 --durations=5 \
    tests/test_cuda.py tests/test_compile.py -k "cuda" 2>&1 | grep -E "PASSED|FAILED|ERROR|SKIPPED|passed|failed|^E |Error" \
    || echo "CUDA tests: exit $?"
echo "CUDA tests: $((SECONDS - start)) s"
[ -f "$out/gpu_sps.md" ] && cat "$out/gpu_sps.md"   # the table again, last
