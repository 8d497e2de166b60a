#!/usr/bin/env bash
# The GPU figures in one run, on a machine with an NVIDIA GPU and JAX's CUDA build:
#   OUT=gpu-out bash benchmarks/gpu.sh [SIZES...]     (default sizes 256:16 512:64)
# It prints the device, checks the rasteriser's GL rules there (JAX against hand-computed
# coverage, and against the GPU's own OpenGL driver, which may round or break ties its own
# way) and the tile-splat kernel against the scan, then runs the frame-loop benchmark
# (benchmarks/loop.py; loop.json), traces its 512² step (benchmarks/profile_loop.py;
# profile/; and again with the tiles summed by the scan), runs the loop again with the
# additive sums patch by patch (patches/), with RUNGS=1 the rung sweep of `jsmoke bench`
# (rungs/), start-up (`jsmoke bench --startup`; startup/), and last the loop again with
# opacity shadow maps.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-gpu-out}
mkdir -p "$OUT"
sizes=("$@")
[ ${#sizes[@]} -gt 0 ] || sizes=(256:16 512:64)
python3 -c "import jax, jaxlib; print('jax', jax.__version__, jax.devices())"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader || true
python3 -m pytest -q -p no:cacheprovider tests/test_raster.py \
    -k "edge_rule or snap or perpendicular or brute_force or gl_bit" 2>&1 | tail -15 | tee "$OUT/raster.log"
# the tile-splat kernel compiled for this GPU against the scan it replaces
python3 -m pytest -q -p no:cacheprovider tests/test_tile_splat.py -k kernel 2>&1 | tail -5 \
    | tee "$OUT/tile_kernel.log"
python3 benchmarks/loop.py --sizes "${sizes[@]}" --frames 24 --out "$OUT" 2>&1 | tee "$OUT/loop.log"
# where the 512^2 step's time goes: its kernels summed by name, and its optimised HLO
python3 benchmarks/profile_loop.py --size 512:64 --out "$OUT/profile" 2>&1 | tee "$OUT/profile.log"
# and with the screen tiles summed by the scan instead of the kernel (`_tile_splat`)
python3 benchmarks/profile_loop.py --size 512:64 --layout uncached_splat=tiles 2>&1 \
    | tee "$OUT/profile_scan.log"
# the same loop with the additive sums patch by patch (the layout's default sums by screen
# tiles, by the kernel): what the tiles' binning buys against a scatter-add a patch pixel
python3 benchmarks/loop.py --sizes "${sizes[@]}" --frames 12 --no-prepared --no-gl \
    --layout uncached_splat=patches --out "$OUT/patches" 2>&1 | tee "$OUT/loop_patches.log"
# the rungs of the model ladder (`jsmoke bench --knobs rung`), when RUNGS=1
if [ "${RUNGS:-0}" = 1 ]; then
    python3 -m jsmoke bench --knobs rung --no-solvers --repeats 5 --out "$OUT/rungs" 2>&1 \
        | tee "$OUT/rungs.log"
fi
# start-up as a user meets it: jsmoke render and the README's main command, first and second
# run, each with an empty compile cache of its own
python3 -m jsmoke bench --startup --out "$OUT/startup" 2>&1 | tee "$OUT/startup.log"
# the loop with the smoke's own shadow (opacity maps, drawn every frame) at the middle size
python3 benchmarks/loop.py --sizes 512:64 --frames 24 --set smoke.shadows=opacity \
    --out "$OUT/opacity" 2>&1 | tee "$OUT/loop_opacity.log"
