"""PGM guidance latency on one CPU thread: median ms per gated call for batches of 1 and 12, torch and numpy paths.

Usage: ``python benchmarks/pgm_latency.py [--model pgm.pt] [--repeats 500]``; prints JSON. BLAS is pinned to one
thread before numpy loads (per-step guidance runs on one thread, see design.md "Runtime rules").
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402

import torch as th  # noqa: E402

from sb3_guider.guidance.pgm import NumpyPGM, PGMConfig, PolicyGuidanceModel, time_inference  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", help="a saved PGM (default: an untrained default-config model)")
    parser.add_argument("--repeats", type=int, default=500)
    args = parser.parse_args()
    th.set_num_threads(1)
    model = PolicyGuidanceModel.load(args.model) if args.model else PolicyGuidanceModel(PGMConfig()).eval()
    result = {
        "config": {k: getattr(model.config, k) for k in ("d_model", "n_heads", "n_layers", "d_ff")},
        "parameters": sum(p.numel() for p in model.parameters()),
        "torch_ms": time_inference(model, (1, 12), args.repeats),
        "numpy_ms": time_inference(NumpyPGM(model), (1, 12), args.repeats),
        "torch": th.__version__,
        "machine": platform.processor() or platform.machine(),
        "load_average": os.getloadavg(),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
