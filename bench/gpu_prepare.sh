#!/usr/bin/env bash
# Prepares .gpu/, on a machine with PyPI, for bench/gpu_run.sh on a GPU machine (Python 3.12,
# torch 2.11, torchvision 0.26, numpy 2.5, no network there): the packages posepipe needs that the
# machine's image lacks, as Python 3.12 wheels from PyPI: trimesh, embreex, lz4, zstandard, and
# dask / distributed with their dependencies (gpu_run.sh installs only those the machine has not
# got); hdf5plugin unpacked with only the lz4 and zstd filters posepipe writes, since the whole
# wheel is 46 MB of the 64 MiB a call may carry. .gpu/ is in .gitignore (so it is carried by name).
#
#   bash bench/gpu_prepare.sh
#   then on the GPU machine, .gpu/ carried beside the working tree, from the repository root:
#   bash bench/gpu_run.sh check; bash bench/gpu_run.sh speed     # the device check (gpu_run.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
rm -rf .gpu && mkdir -p .gpu/whl
platform=(--only-binary=:all: --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64
          --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
python3 -m pip download -q --no-deps "${platform[@]}" -d .gpu/whl trimesh embreex lz4 zstandard
# dask and distributed with what they need (pure Python but for psutil, msgpack, pyyaml, tornado, markupsafe)
python3 -m pip download -q "${platform[@]}" -d .gpu/whl distributed dask
python3 -m pip install -q --no-deps --no-compile "${platform[@]}" --target .gpu/hdf5 hdf5plugin
find .gpu/hdf5/hdf5plugin/plugins -type f ! -name 'libh5lz4*' ! -name 'libh5zstd*' -delete
# the filters left are the only ones hdf5plugin tries to register at import
sed -i "s/'embedded_filters': ([^)]*)/'embedded_filters': ('lz4', 'zstd')/" .gpu/hdf5/hdf5plugin/_config.py
grep -q "'embedded_filters': ('lz4', 'zstd')" .gpu/hdf5/hdf5plugin/_config.py
ls .gpu/whl
du -sh .gpu
