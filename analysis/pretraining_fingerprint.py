"""One cell's pre-training, built afresh, and what identifies it: is a difference in the code?

Builds the pre-trained agent a cell of ``--matrix`` would use for ``--seed`` in a temporary
cache (nothing is reused or kept) and prints, as one JSON line, its BC loss, the number of
retained transitions, SHA-256 prefixes of the retained observations and of the policy's weights,
the cache key, the CPU, and the seconds it took. Run it at two commits of the package on one
machine (``PYTHONPATH=<checkout> python analysis/pretraining_fingerprint.py``): equal lines
mean the code computes the same pre-training there, so a difference from a committed
``pretraining/seed<k>.json`` lies in the machine. It uses only the API the package has had
since ``main:laptop`` was committed (``eaddf91``).

    python analysis/pretraining_fingerprint.py [--matrix main:laptop] [--seed 0] [--threads 1]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import torch

from forgetting_bench.errors import ForgettingBenchError
from forgetting_bench.experiment.matrix import load_matrix
from forgetting_bench.testbeds.robotic.pretrained import pretrain

try:
    from forgetting_bench.provenance import cpu_model
except ImportError:  # the package before ee49415
    cpu_model = platform.processor


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matrix", default="main:laptop")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (cells use 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    try:
        matrix, preset = load_matrix(args.matrix)
        robotic = [c for c in matrix.cells(preset) if c.testbed == "robotic"]
    except ForgettingBenchError as error:
        sys.exit(f"error: {error}")
    cell = next((c for c in robotic if c.seed == args.seed), None)
    if cell is None:
        seeds = ", ".join(map(str, sorted({c.seed for c in robotic}))) or "none (no robotic cells)"
        sys.exit(f"error: no robotic cell of seed {args.seed} in {args.matrix}; seeds: {seeds}")
    config = cell.config.pretrain_config(cell.seed)
    with tempfile.TemporaryDirectory() as cache:
        start = time.perf_counter()
        artefact = pretrain(config, Path(cache))
        seconds = time.perf_counter() - start
        summary = artefact.summary
        with zipfile.ZipFile(artefact.path / "model.zip") as model:
            weights = model.read("policy.pth")
        observations = artefact.transitions().observations
    print(json.dumps({
        "matrix": args.matrix, "seed": args.seed, "threads": args.threads,
        "bc_final_loss": summary["bc_final_loss"],
        "transitions": summary.get("critic_fit", {}).get("transitions", len(observations)),
        "observations_sha256": _sha(observations.tobytes()),
        "policy_sha256": _sha(weights),
        "key": summary["key"], "cpu": cpu_model(),
        "seconds": round(seconds, 1),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
