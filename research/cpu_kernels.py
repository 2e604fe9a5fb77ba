"""Whether the CPU kernels torch dispatches to change the weights a seeded training run ends with.

Trains the small planner of tests/planner/test_planner.py (same data, seed and settings) once per capability, each in a
fresh process because torch reads ``ATEN_CPU_CAPABILITY`` at import, and prints the weights hash and final loss.
Different hashes mean a planner pretrained on another CPU is another planner (docs/benchmarks.md).

Usage: python -m research.cpu_kernels [--capabilities default,avx2]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_TRAIN = """
import torch
from tests.fakes.planners import CFG, fake_data
from clap.planner.reference import ReferencePlanner
from clap.planner.train import TrainSettings, train
torch.set_num_threads(2)
data = fake_data(64)
torch.manual_seed(0)
model = ReferencePlanner(CFG)
losses = train(model, data, TrainSettings(epochs=6, batch_size=8, seed=3), show_progress=False)
print(torch.backends.cpu.get_cpu_capability(), model.weights_hash()[:16], f"{losses[-1]:.10f}")
"""


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--capabilities", default="default,avx2")
    args = parser.parse_args()
    print("| asked | used | weights hash | final loss |\n|---|---|---|---|")
    for cap in args.capabilities.split(","):
        env = {**os.environ, "ATEN_CPU_CAPABILITY": cap, "PYTHONPATH": str(ROOT)}
        line = subprocess.run([sys.executable, "-c", _TRAIN], env=env, cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout.split()
        print(f"| {cap} | {line[0]} | {line[1]} | {line[2]} |")


if __name__ == "__main__":
    main()
