#!/usr/bin/env bash
# GPU check: on a machine with one or more CUDA GPUs, time the core update on CUDA and
# run a short training with one learner per GPU. Prints the figures; never needed by CI.
# Usage: bash cluster/gpu_check.sh   (from the repository root, package installed)
set -euo pipefail
PY=${PYTHON:-python}
$PY - <<'PY'
import torch
assert torch.cuda.is_available(), "no CUDA device visible"
print("device:", torch.cuda.get_device_name(0), "count:", torch.cuda.device_count(),
      "torch", torch.__version__)
PY
echo "== core update on CUDA (paper shapes, then n = 6 / B = 1024 / E = 10) =="
$PY -m plcql_ray.bench core --device cuda --iters 50 --json /tmp/plcql-gpu-core-n3.json
$PY -m plcql_ray.bench core --device cuda --agents 6 --iters 50 --json /tmp/plcql-gpu-core-n6.json
$PY -m plcql_ray.bench core --device cuda --agents 6 --iters 50 --compile --precision bfloat16 \
    --json /tmp/plcql-gpu-core-n6-bf16.json
$PY -m plcql_ray.bench core --device cuda --agents 6 --variant spacql --iters 20
echo "== short training, one learner per GPU =="
NG=$($PY -c "import torch; print(torch.cuda.device_count())")
$PY -m plcql_ray.train --num-updates 500 --eval-every 250 --eval-episodes 20 \
    --num-learners "$NG" --num-gpus-per-learner 1 --output /tmp/plcql-gpu-train --quiet
$PY -c "import json; r=json.load(open('/tmp/plcql-gpu-train/result.json')); print('train updates/s', r['updates_per_s'], 'return', r['return_mean'])"
