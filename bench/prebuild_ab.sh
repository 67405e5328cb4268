#!/bin/bash
# CUDA kernel packs for `gpu_session.sh ab17` (bench/prebuild_cuda.py), built on a CPU machine: each of the mode's
# bench/throughput.py invocations is run here at N = 300, one process each as there (a module's hash depends on
# what the process created before it loads), for the current code (settle + save, then load) and for the old code
# (load), and the modules each process loads are packed into one tar.xz per version.
#   PY: the Python of a venv with the GPU machine's Warp version (the kernel cache is per version), e.g.
#       a venv with warp-lang 1.19.0; NEW / OLD: directories holding a sqwarp package with its kernels inside,
#       as bench/old_code.sh makes them
#   bash bench/old_code.sh HEAD /tmp/new_code && bash bench/old_code.sh 02cbc78 runs/old_code
#   bash bench/prebuild_ab.sh /tmp/new_code runs/old_code .gpu/kcache-ab17
# writes .gpu/kcache-ab17-new.tar.xz and .gpu/kcache-ab17-old.tar.xz
set -eu
NEW=$(cd "$1" && pwd -P)
OLD=$(cd "$2" && pwd -P)
PREFIX=$3
PY=${PY:-python3}
SHAPES=${AB_SHAPES:-A1-B5 A3-B2 A1-B2}
W=$(mktemp -d)
trap 'rm -rf "$W"' EXIT
common="--device cpu --snapshot host --lean --out $W/json"
for s in $SHAPES; do
  PYTHONPATH=$NEW $PY bench/prebuild_cuda.py --out "$W/new-settle-$s.tar.xz" -- bench/throughput.py $common \
    --n 300 --shapes "$s" --settle-steps ${SETTLE:-2000} --steps 0 --save-bed "$W/bed-$s.npz" 2>&1 | grep "^prebuild"
done
for s in $SHAPES; do
  for v in new old; do
    pp=$NEW; [ $v = old ] && pp=$OLD
    PYTHONPATH=$pp $PY bench/prebuild_cuda.py --out "$W/$v-load-$s.tar.xz" -- bench/throughput.py $common \
      --load-bed "$W/bed-$s.npz" --steps 20 --tag ${v}_r1 2>&1 | grep "^prebuild" &
  done
  wait
done
for v in new old; do
  mkdir -p "$W/$v"
  for p in "$W/$v"-*.tar.xz; do tar -C "$W/$v" -xJf "$p"; done
  tar -C "$W/$v" -cJf "$PREFIX-$v.tar.xz" .
  echo "$PREFIX-$v.tar.xz: $(find "$W/$v" -type d -mindepth 1 | wc -l) modules, $(du -h "$PREFIX-$v.tar.xz" | cut -f1)"
done
