#!/usr/bin/env bash
# The device check of a GPU machine (Python 3.12, torch 2.11, no network there): prepare .gpu/ with
# bench/gpu_prepare.sh on a machine with PyPI, carry it to the GPU machine beside the working tree,
# then run from the repository root, each part a call of its own:
#
#   bash bench/gpu_run.sh check      # at most 5 minutes: bench/gpu_check.py
#   bash bench/gpu_run.sh speed      # at most 4 minutes: bench/train.py on the GPU
#   bash bench/gpu_run.sh accuracy   # not part of the check, a 10-minute call of its own
#
# check and speed together take at most 9 minutes of commands (each part's limit below; the wheels'
# install and nvidia-smi about 30 s more each), so both fit in 15 minutes of a machine with its start.
# check: the CUDA path (environment and API choices, the training step under
# torch.cuda.set_sync_debug_mode("warn"), torchrun --nproc-per-node 1 with NCCL and the refusal of
# more processes than GPUs). speed: bench/train.py's mg+ step, ResNet-50 at 224 px, batch 96
# (r = 4), in bf16 and fp32, posepipe's loop against the bare step. accuracy: one mg+ run of
# ResNet-50 at 224 px on the accuracy benchmark's data (bench/accuracy.py --gpu). Records
# (bench/record.py) go to $OUT/records where $OUT names a folder that comes back from the machine,
# else bench/results; the logs beside.
set -euo pipefail
cd "$(dirname "$0")/.."
part=${1:-}
case "$part" in check|speed|accuracy) ;; *) echo "usage: bash bench/gpu_run.sh check|speed|accuracy" >&2; exit 2 ;; esac
out=${OUT:-bench/results}
mkdir -p "$out"
site="$PWD/.gpu/site"
mkdir -p "$site"
# only the distributions this machine lacks (its own torch, numpy, ... stay the ones in use)
python3 - "$site" <<'EOF'
import subprocess, sys
from importlib import metadata
from pathlib import Path

missing = []
for wheel in sorted(Path(".gpu/whl").glob("*.whl")):
    name = wheel.name.split("-")[0]
    try:
        metadata.distribution(name)
    except metadata.PackageNotFoundError:
        missing.append(str(wheel))
print("installing", " ".join(Path(w).name.split("-")[0] for w in missing) or "nothing")
if missing:
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--no-compile",
                    "--no-cache-dir", "--target", sys.argv[1], *missing], check=True)
EOF
python3 -m pip install -q --no-index --no-deps --no-build-isolation --no-compile --no-cache-dir --target "$site" .
export PYTHONPATH="$site:$PWD/.gpu/hdf5" PYTHONUNBUFFERED=1 POSEPIPE_PROGRESS=0
if [ -n "${OUT:-}" ]; then export POSEPIPE_BENCH_RESULTS="$OUT/records"; fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/gpu.txt"
python3 -c "import posepipe.cli.app, posepipe.training.loop, trimesh, embreex, lz4, zstandard, hdf5plugin, distributed"
status=0
case "$part" in
  check)
    timeout 270 python3 bench/gpu_check.py 2>&1 | tee "$out/gpu-check.txt" || status=1
    ;;
  speed)
    timeout 210 python3 bench/train.py --device cuda --threads 4 --per-category 4 --repeats 2 \
        --config resnet50:224:bf16 --config resnet50:224:fp32 2>&1 | tee "$out/train-gpu.txt" || status=1
    ;;
  accuracy)
    timeout 570 python3 bench/accuracy.py --gpu --jobs 16 --workdir bench-accuracy-work/gpu 2>&1 \
        | tee "$out/accuracy-gpu.log" || status=1
    ;;
esac
exit "$status"
