#!/usr/bin/env bash
# The mesh stage on the CPU and on an NVIDIA GPU, one 5 mm frameset, and whether the two meshes
# agree (issue 15). One script, from a fresh checkout, meant to finish in under 8 minutes:
#
#   bash bench/device_check.sh [WORKDIR]          # default WORKDIR: /tmp/station-device-check
#   VOXEL=0.02 PYTHON=.venv/bin/python bash bench/device_check.sh   # a quick run of the flow
#
# 1. set-up: a venv in WORKDIR with the project's dependencies but PyQt6 (pip; the wheels of
#    open3d ≥ 0.19 for Linux x86-64 carry CUDA), unless $PYTHON names a Python that already
#    imports open3d, numpy, scipy, cv2, distributed;
# 2. a one-frameset synthetic session (`python -m sim make WORKDIR/session --frames 1`);
# 3. `bench/bench_mesh.py WORKDIR/session --voxel 0.005 --paths cpu,cuda:0` — today's mesh path
#    on both devices, timed per stage, accuracy against the ground truth, and the GPU mesh
#    compared with the CPU one;
# 4. the verdict: they agree when the triangle counts are within 1 % and the GPU mesh's vertices
#    lie within 0.5 mm of the CPU surface on average (99th percentile within 2 mm), and its
#    accuracy is within 0.2 mm of the CPU mesh's. Exit 1 if not.
#
# Without CUDA (no NVIDIA driver, no GPU, or a CPU-only Open3D) it says so, runs the CPU half,
# and exits 0. Output: WORKDIR/device_check.json and the tables on stdout.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WORK="${1:-/tmp/station-device-check}"
mkdir -p "$WORK"
export OPENBLAS_NUM_THREADS=1 PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" QT_QPA_PLATFORM=offscreen
start=$(date +%s)
say() { echo "[device_check $(( $(date +%s) - start )) s] $*"; }

PY="${PYTHON:-}"
if [[ -z "$PY" ]] || ! "$PY" -c "import open3d, numpy, scipy, cv2, distributed" 2>/dev/null; then
  PY="$WORK/venv/bin/python"
  if ! "$PY" -c "import open3d, numpy, scipy, cv2, distributed" 2>/dev/null; then
    say "setting up $WORK/venv"
    python3 -m venv "$WORK/venv"
    "$PY" -m pip install -q --upgrade pip
    # the project's dependencies less the GUI toolkit (not needed here, and the largest)
    deps=$("$PY" - "$ROOT/pyproject.toml" <<'EOF'
import sys, tomllib
deps = tomllib.load(open(sys.argv[1], "rb"))["project"]["dependencies"]
print(" ".join(d for d in deps if not d.lower().startswith("pyqt6")))
EOF
)
    # shellcheck disable=SC2086
    "$PY" -m pip install -q $deps
  fi
fi
if ! "$PY" -c "import open3d" 2>"$WORK/open3d_import.txt"; then
  if grep -q libusb "$WORK/open3d_import.txt" && command -v apt-get >/dev/null && [[ $(id -u) == 0 ]]; then
    say "open3d needs libusb-1.0: installing it"
    apt-get install -y -q libusb-1.0-0 >/dev/null
  else
    cat "$WORK/open3d_import.txt" >&2
    echo "device_check: open3d does not import (see above; on Debian/Ubuntu: apt-get install libusb-1.0-0)" >&2
    exit 2
  fi
fi
say "set up: $("$PY" -c 'import open3d as o; print("open3d", o.__version__, "CUDA", o.core.cuda.is_available())')"

if [[ ! -f "$WORK/session/session.json" ]]; then
  rm -rf "$WORK/session"
  say "rendering a one-frameset session"
  "$PY" -m sim make "$WORK/session" --frames 1 --seed 0 --quiet --workers "$(nproc)"
fi

if "$PY" -c "import open3d as o, sys; sys.exit(0 if o.core.cuda.is_available() else 1)"; then
  paths="cpu,cuda:0"
else
  paths="cpu"
  say "no CUDA device for Open3D here (no NVIDIA driver or GPU, or a CPU-only build): the GPU half is skipped"
fi
VOXEL="${VOXEL:-0.005}"
say "timing the ${VOXEL} m mesh on: $paths"
"$PY" "$ROOT/bench/bench_mesh.py" "$WORK/session" --frames 1 --voxel "$VOXEL" --paths "$paths" \
  --json "$WORK/device_check.json"

"$PY" - "$WORK/device_check.json" <<'EOF'
import json, sys
doc = json.load(open(sys.argv[1]))
rows = {r["path"]: r for r in doc["rows"]}
if "cuda:0" not in rows:
    print(f"device_check: CPU half done ({rows['cpu']['wall_s']:.1f} s a frameset at {doc['voxel_m'] * 1000:g} mm); "
          "GPU half not run: no CUDA")
    sys.exit(0)
cpu, gpu, agree = rows["cpu"], rows["cuda:0"], doc["agreement_with_first"]["cuda:0"]
tri_ratio = agree["triangles"] / max(cpu["triangles_M"] * 1e6, 1)
same = agree["same_triangles"]
checks = {
    "triangle count within 1 %": abs(tri_ratio - 1) <= 0.01,
    "vertices within 0.5 mm of the CPU surface (mean)": same or agree["vertex_to_ref_mean_mm"] <= 0.5,
    "… and 2 mm (99th percentile)": same or agree["vertex_to_ref_p99_mm"] <= 2.0,
    "accuracy within 0.2 mm of the CPU mesh's": abs(gpu.get("accuracy_mm", 0) - cpu.get("accuracy_mm", 0)) <= 0.2,
}
for what, ok in checks.items():
    print(f"device_check: {'ok  ' if ok else 'FAIL'} {what}")
print(f"device_check: {doc['voxel_m'] * 1000:g} mm frameset CPU {cpu['wall_s']:.1f} s, GPU {gpu['wall_s']:.1f} s "
      f"(fusion {cpu['tsdf_s']:.1f} s against {gpu['tsdf_s']:.1f} s)")
sys.exit(0 if all(checks.values()) else 1)
EOF
say "done"
