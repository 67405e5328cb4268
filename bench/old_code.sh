#!/bin/bash
# An earlier commit's sqwarp as one importable package, for same-bed A/B timing (gpu_session.sh ab17):
#   bash bench/old_code.sh [COMMIT (02cbc78)] [DEST (runs/old_code)]
# The editable install maps sqwarp.kernels to ./kernels and sqwarp.configs to ./configs, so a copy of sqwarp/ alone
# would import the current kernels: the commit's kernels/ and configs/ go inside the package, and its commit into
# DEST/COMMIT. Use it with PYTHONPATH=DEST (imports checked by the ab17 mode).
set -eu
commit=${1:-02cbc78}
dest=${2:-runs/old_code}
rm -rf "$dest"
mkdir -p "$dest"
git archive "$commit" sqwarp kernels configs | tar -x -C "$dest"
mv "$dest/kernels" "$dest/sqwarp/kernels"
mv "$dest/configs" "$dest/sqwarp/configs"
git rev-parse --short "$commit" > "$dest/COMMIT"
echo "$dest: sqwarp of $(cat "$dest/COMMIT") ($(du -sh "$dest" | cut -f1))"
