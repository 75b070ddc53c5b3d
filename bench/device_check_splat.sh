#!/usr/bin/env bash
# Splat training on an NVIDIA GPU (issue 16): the same loop as on the CPU, through gsplat's CUDA
# kernels, on the synthetic lab at 960 × 540, against the simulator's truth at novel views; the
# sibling of bench/device_check.sh (issue 15) and, like it, meant to finish in under 8 minutes:
#
#   bash bench/device_check_splat.sh [WORKDIR]     # default WORKDIR: /tmp/station-device-check-splat
#
# 1. set-up: a venv in WORKDIR with the project's dependencies but PyQt6, torch==2.13.0 from PyPI
#    (its Linux build carries CUDA) and gsplat==1.5.3 built without build isolation (its setup
#    imports torch; its kernels compile on first use, which needs nvcc: 2–4 minutes once),
#    unless $PYTHON names a Python that already imports torch with CUDA and gsplat;
# 2. `bench/accuracy_splat_train.py table --device cuda --scale 0.5 --iterations 2000,7000`
#    (the fast and default presets' schedules; `best`'s 30 000 iterations do not fit the 8
#    minutes with the kernel build) and `warm` at 2000: trained vs init PSNR / SSIM at the
#    novel views, time per schedule, warm start vs from scratch at equal time;
# 3. the verdict: trained beats init by ≥ 3 dB at the novel views, warm beats scratch by ≥ 1 dB
#    at equal time. Exit 1 if not.
#
# Without CUDA it says so and exits 0 (the CPU figures are docs/accuracy.md's). Output:
# WORKDIR/splat_table.json, WORKDIR/splat_warm.json and the tables on stdout.
# Not yet run on a GPU: no device was lent to the session that wrote it.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WORK="${1:-/tmp/station-device-check-splat}"
mkdir -p "$WORK"
export OPENBLAS_NUM_THREADS=1 PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" QT_QPA_PLATFORM=offscreen
start=$(date +%s)
say() { echo "[device_check_splat $(( $(date +%s) - start )) s] $*"; }
ok_py() { "$1" -c "import torch, gsplat, open3d, cv2, scipy, sys; sys.exit(0 if torch.cuda.is_available() else 3)" 2>/dev/null; }

PY="${PYTHON:-}"
if [[ -z "$PY" ]] || ! ok_py "$PY"; then
  PY="$WORK/venv/bin/python"
  if ! ok_py "$PY"; then
    say "setting up $WORK/venv"
    python3 -m venv "$WORK/venv"
    "$PY" -m pip install -q --upgrade pip
    deps=$("$PY" - "$ROOT/pyproject.toml" <<'EOF'
import sys, tomllib
doc = tomllib.load(open(sys.argv[1], "rb"))["project"]
deps = [d for d in doc["dependencies"] if not d.lower().startswith("pyqt6")]
print(" ".join(deps + doc["optional-dependencies"]["splat"]))
EOF
)
    # shellcheck disable=SC2086
    "$PY" -m pip install -q $deps ninja jaxtyping rich
    "$PY" -m pip install -q --no-build-isolation gsplat==1.5.3
  fi
fi
if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  say "no CUDA device for torch here: the GPU check is skipped (CPU figures: docs/accuracy.md, Trained splats)"
  exit 0
fi
say "set up: $("$PY" -c 'import torch, gsplat; print("torch", torch.__version__, "gsplat", gsplat.__version__, torch.cuda.get_device_name())')"
B="$ROOT/bench/accuracy_splat_train.py"
common=(--device cuda --scale 0.5 --voxel 0.02 --budget 1000000 --n-random 16 --work "$WORK")
say "trained vs init, 2000 and 7000 iterations, SH 0 and 1"
"$PY" "$B" table "${common[@]}" --iterations 2000,7000 --sh 0,1 --json "$WORK/splat_table.json"
say "warm start vs from scratch at equal time, 2000 iterations"
"$PY" "$B" warm "${common[@]}" --iterations 2000 --sh 1 --json "$WORK/splat_warm.json"
"$PY" - "$WORK/splat_table.json" "$WORK/splat_warm.json" <<'EOF'
import json, sys
table, warm = (json.load(open(p)) for p in sys.argv[1:3])
gain = min(r["trained_psnr_db"] - r["init_psnr_db"] for r in table["rows"])
checks = {"trained beats init by ≥ 3 dB at the novel views (every row)": gain >= 3.0,
          "warm start ≥ 1 dB over scratch at equal time": warm["novel_gain_db"] >= 1.0}
for what, ok in checks.items():
    print(f"device_check_splat: {'ok  ' if ok else 'FAIL'} {what}")
print(f"device_check_splat: least gain {gain:.2f} dB; warm − scratch {warm['novel_gain_db']:.2f} dB")
sys.exit(0 if all(checks.values()) else 1)
EOF
say "done"
