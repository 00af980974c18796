"""Where a scoring model's CPU goes, by ONNX operator type (onnxruntime's profiler), and its CPU per run.

    python profile_ops.py MODEL.onnx [--threads 1] [--n 300] [--rows 375]

A KITTI-sized input (1242 x ROWS, random pixels) with N random boxes (bench.py's), intra-op spinning off as
in the stage. Prints wall and CPU (process time: every ONNX Runtime thread) p50 over 9 runs, then the share
of each operator type in the profiled node time. `--rows` crops the image to its lowest ROWS rows (the
boxes move with it), to see what a row band would save.
"""
import argparse
import collections
import json
import os
import time

import numpy as np
import onnxruntime as ort

from bench import feed_for


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--rows", type=int, default=375)
    a = ap.parse_args()
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.enable_profiling = True
    sess = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    feed = feed_for(sess, 1.0, a.n, np.random.default_rng(0))
    cut = 375 - a.rows
    feed["image"] = np.ascontiguousarray(feed["image"][:, :, cut:, :])
    for k in ("rois", "context_rois"):
        feed[k] = feed[k].copy()
        feed[k][:, [1, 3]] = np.clip(feed[k][:, [1, 3]] - cut, 0, a.rows)
    sess.run(None, feed)
    wall, cpu = [], []
    for _ in range(9):
        t, c = time.perf_counter(), time.process_time()
        sess.run(None, feed)
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    print(f"{os.path.basename(a.model)}: {a.threads} threads, N {a.n}, 1242x{a.rows}: "
          f"wall p50 {np.median(wall):.1f} ms, CPU p50 {np.median(cpu):.1f} core-ms")
    path = sess.end_profiling()
    events = json.load(open(path))
    os.remove(path)
    by_op = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            by_op[e["args"].get("op_name", "?")] += e["dur"]
    total = sum(by_op.values()) or 1
    for op, us in by_op.most_common(8):
        print(f"  {op}: {100 * us / total:.1f} %")


if __name__ == "__main__":
    main()
