"""``ccisac-complexity [--json]``: model complexity beside the paper's Table 1.

For each model: parameters; FLOPs = 2 x MACs as counted by ``torch.utils.flop_counter.FlopCounterMode``
(it counts the matrix products and convolutions; element-wise ops, softmax and normalisation are
not counted, as in the usual FLOP tools; the fused Transformer fast path is switched off while
counting, since its single kernel is invisible to the counter); size [MB] = bytes of the float32 parameters and buffers
/ 10^6; CPU latency of one batch-1 call on one thread (``torch.set_num_threads(1)``) of the form the
BS node runs (the frozen TorchScript of :mod:`ccisac_bs.models.inference`; ``--eager`` measures the
eager module instead): 10 warm-up calls, then the mean and the 99th percentile of ``--runs`` calls
(>= 30, docs/reference.md section 2).

The shipped weights are used where they exist (latency and FLOPs do not depend on the values).
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from ccisac_msgs_py import cli

from . import MODEL_NAMES, build_model, example_inputs
from .inference import freeze_for_inference

#: The models reported, in the order of the table: every model of the registry (``ccisac_bs.models``).
REPORTED = MODEL_NAMES
#: Warm-up calls before timing and the least number of timed calls (docs/reference.md section 2).
WARMUP_CALLS = 10
MIN_RUNS = 30
DEFAULT_RUNS = 300
#: Paper Table 1 (docs/reference.md section 1): params, FLOPs, latency [ms]; None = not given.
PAPER_TABLE1 = {
    "v2eda": {"name": "Vision-only (V2EDA)", "params": 9_226, "flops": 290_000, "latency_ms": 0.91},
    "echo-only": {"name": "Echo-only", "params": 2_545, "flops": 27_500, "latency_ms": 0.51},
    "mmfe": {"name": "MMFE", "params": 2_665, "flops": 28_100, "latency_ms": 1.40},
    "mmfe-nofuse": {"name": "MMFE w/o Fuse", "params": 2_653, "flops": None, "latency_ms": 0.66},
}


def _load(name: str) -> torch.nn.Module:
    from .weights import load_weights

    try:
        return load_weights(name)[0]
    except (FileNotFoundError, ValueError):
        return build_model(name).eval()


def measure(name: str, runs: int = DEFAULT_RUNS, eager: bool = False) -> dict:
    """Complexity figures of model ``name`` (keys as in ``--json``)."""
    if runs < MIN_RUNS:
        raise ValueError(f"runs: expected >= {MIN_RUNS}, got {runs}")
    model = _load(name).eval()
    x = example_inputs(name, batch=1)
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)  # the fused encoder kernel hides its matmuls from the counter
    try:
        with FlopCounterMode(display=False) as counter, torch.no_grad():
            model(*x)
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    size = sum(t.numel() * t.element_size() for t in [*model.parameters(), *model.buffers()])
    fn = model if eager else freeze_for_inference(model, name)
    times = np.empty(runs)
    with torch.inference_mode():
        for _ in range(WARMUP_CALLS):
            fn(*x)
        for i in range(runs):
            t0 = time.perf_counter()
            fn(*x)
            times[i] = time.perf_counter() - t0
    return {
        "params": int(sum(p.numel() for p in model.parameters())),
        "flops": int(counter.get_total_flops()),
        "size_mb": round(size / 1e6, 4),
        "latency_ms_mean": round(float(times.mean() * 1e3), 4),
        "latency_ms_p99": round(float(np.percentile(times, 99) * 1e3), 4),
    }


def main(argv: list[str] | None = None) -> int:
    ap = cli.ArgumentParser(prog="ccisac-complexity", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print model name -> figures as JSON")
    ap.add_argument("--runs", type=int, default=DEFAULT_RUNS, help=f"timed calls per model (>= {MIN_RUNS})")
    ap.add_argument("--eager", action="store_true", help="time the eager module instead of the frozen form")
    ap.add_argument("--models", nargs="+", choices=REPORTED, default=list(REPORTED))
    args = ap.parse_args(argv)
    if args.runs < MIN_RUNS:
        ap.error(f"--runs must be >= {MIN_RUNS}")
    torch.set_num_threads(1)
    res = {name: measure(name, args.runs, args.eager) for name in args.models}
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    mode = "eager" if args.eager else "frozen TorchScript"
    print(f"CPU latency: batch 1, 1 thread, {mode}, {WARMUP_CALLS} warm-ups, {args.runs} runs")
    print(f"{'model':<20}{'params':>8}{'FLOPs':>10}{'MB':>8}{'mean ms':>9}{'p99 ms':>9}   paper (params, FLOPs, ms)")
    for name, r in res.items():
        p = PAPER_TABLE1.get(name)
        paper = "" if p is None else f"   {p['params']}, {p['flops'] or '-'}, {p['latency_ms']}  [{p['name']}]"
        print(f"{name:<20}{r['params']:>8}{r['flops']:>10}{r['size_mb']:>8.3f}{r['latency_ms_mean']:>9.3f}"
              f"{r['latency_ms_p99']:>9.3f}{paper}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
