#!/usr/bin/env bash
# Measures the GPU backend on whatever adapter this machine has, next to the CPU backend:
# raw batch throughput (1k, 4k, 16k, 64k candidates) and 10 000-node trees at the planner's
# default batch and at GPU-sized batches, then the replans of the constrained robust trees
# (subsurface_sphere, vessel_mesh: the first plan and 3 rescans, seeds 1-3) on both
# backends. Usage: scripts/gpu-bench.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-gpu-bench-out}
mkdir -p "$out"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
cargo build --release -q
rats=target/release/rats
(command -v nvidia-smi >/dev/null && nvidia-smi -L) > "$out/device.txt" 2>&1 || true
$rats bench --backend cpu --json --repeat 5 > "$out/cpu.json"
$rats bench --backend gpu --json --repeat 9 --batches 1024,4096,16384,65536,262144 > "$out/gpu.json"
for b in 4096 16384 65536; do
  $rats bench --backend gpu --json --repeat 9 --batch "$b" --batches 1024 > "$out/gpu-tree-batch$b.json"
done
for sc in subsurface_sphere scenarios/vessel_mesh.toml; do
  name=$(basename "$sc" .toml)
  for be in cpu gpu; do
    $rats bench --scenario "$sc" --seeds 1,2,3 --rescans 3 --repeat 1 --backend "$be" --json > "$out/replan-$name-$be.json"
  done
done
$rats run scenarios/square_well.toml --backend cpu --seed 1 --json --out "$out/run-cpu" > /dev/null
$rats run scenarios/square_well.toml --backend gpu --seed 1 --json --out "$out/run-gpu" > /dev/null
python3 - "$out" <<'PY'
import json, sys, glob, os
d = sys.argv[1]
for f in sorted(glob.glob(os.path.join(d, "*.json"))):
    v = json.load(open(f))
    if "scenario" in v:
        r = v["replan_ms"]
        print(os.path.basename(f), v["adapter"], "replan_ms median %.1f p95 %.1f max %.1f over %d" % (r["median"], r["p95"], r["max"], r["count"]))
        continue
    print(os.path.basename(f), v["adapter"], "tree_ms %.2f" % v["tree_ms"], "tree evals/s %.3g" % v["evaluations_per_s"],
          " ".join("b%d:%.3g/s" % (r["batch"], r["evaluations_per_s"]) for r in v["batches"]))
for k in ["run-cpu", "run-gpu"]:
    m = json.load(open(os.path.join(d, k, "metrics.json")))
    print(k, m["backend"], "iou %.4f oc %.2f uc %.2f rmse %.4f shots %d" % (m["iou"], m["overcut_pct"], m["undercut_pct"], m["rmse_mm"], m["shots"]))
PY
