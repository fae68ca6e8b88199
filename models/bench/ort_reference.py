#!/usr/bin/env python3
"""Reference timing for `skylane bench model`: runs an ONNX graph (the bytes skylane wrote for
its fp32 or INT8 backbone) with onnxruntime from Python and prints one JSON line.

    python3 models/bench/ort_reference.py GRAPH.onnx --batch 8 --iters 5 --threads 2

Input: float32 [batch, H, W, 3] (H, W read from the graph), filled with the same
deterministic pattern skylane uses (value i = (i * 7919) mod 256), so the output sums can be
compared as a check that both sides ran the same computation.
Needs: numpy, onnxruntime (e.g. `pip install onnxruntime==1.32.0`).
"""
import argparse
import json
import statistics
import time

import numpy as np
import onnxruntime as ort


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("graph")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=0, help="intra-op threads, 0 = all cores")
    a = ap.parse_args()

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if a.threads > 0:
        so.intra_op_num_threads = a.threads
    sess = ort.InferenceSession(a.graph, so, providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    _, h, w, c = inp.shape
    n = a.batch * h * w * c
    x = ((np.arange(n, dtype=np.int64) * 7919) % 256).astype(np.float32).reshape(a.batch, h, w, c)
    for _ in range(a.warmup):
        out = sess.run(None, {inp.name: x})[0]
    times = []
    for _ in range(a.iters):
        t0 = time.perf_counter()
        out = sess.run(None, {inp.name: x})[0]
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    best = min(times)
    print(json.dumps({
        "onnxruntime": ort.__version__,
        "batch": a.batch,
        "width": w,
        "height": h,
        "iters": a.iters,
        "ms_per_batch": med * 1e3,
        "ms_per_frame": med * 1e3 / a.batch,
        "ms_per_frame_min": best * 1e3 / a.batch,
        "ms_per_frame_runs": [t * 1e3 / a.batch for t in times],
        "output_sum": float(out.astype(np.float64).sum()),
        "output_shape": list(out.shape),
    }))


if __name__ == "__main__":
    main()
