#!/usr/bin/env bash
# Developer tool: repack the warp-lang wheel parts of .devwheels/ (../shared/tools/warp-wheel-parts.sh) as a
# tar.xz of the unpacked wheel (101 MB against 142 MB) in two parts under .dwx/, so the GPU machine gets it in
# two runs instead of four (a run carries at most 64 MiB): run 1 carries .dwx/x0 and copies it to /tmp/wparts/,
# run 2 carries .dwx/x1 and .dwx/sha256 and runs tools/gpu_check.sh, which unpacks it into /tmp/site.
# .dwx/ goes into .git/info/exclude, so nothing of it is committed. xz takes ~3 minutes on two cores.
set -euo pipefail
top=$(git rev-parse --show-toplevel)
cd "$top"
grep -qx '/.dwx/' .git/info/exclude 2>/dev/null || echo '/.dwx/' >> .git/info/exclude
if [ ! -f .dwx/x1 ]; then
  tmp=$(mktemp -d)
  (cd .devwheels && cat part0* > "$tmp/w.whl" && echo "$(cat sha256)  $tmp/w.whl" | sha256sum -c -)
  mkdir -p "$tmp/u" .dwx
  (cd "$tmp/u" && python3 -m zipfile -e "$tmp/w.whl" . && tar -cf - . | xz -9 -T0 > "$tmp/w.tar.xz")
  (cd .dwx && split -n 2 -d -a 1 "$tmp/w.tar.xz" x && sha256sum "$tmp/w.tar.xz" | cut -d' ' -f1 > sha256)
  rm -rf "$tmp"
fi
ls -la .dwx
