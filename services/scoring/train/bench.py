"""onnxruntime CPU timing of a scoring model: a KITTI-sized image (1242x375 x scale) and N proposals.

    python bench.py MODEL.onnx [--threads 2] [--scales 1.0 1.5 2.0] [--n 100 300 1000 2000] [--reps 5]

Prints a markdown table of the median wall-clock time of one session.run (ms).
"""
import argparse
import statistics
import time

import numpy as np
import onnxruntime as ort


def feed_for(sess, scale, n, rng):
    h, w = round(375 * scale), round(1242 * scale)
    x1 = rng.uniform(0, w - 60, n)
    y1 = rng.uniform(h * 0.3, h * 0.7, n)
    bw = rng.uniform(20, 200, n) * scale
    bh = rng.uniform(20, 120, n) * scale
    rois = np.stack([x1, y1, np.minimum(x1 + bw, w), np.minimum(y1 + bh, h)], 1).astype(np.float32)
    cx, cy = (rois[:, 0] + rois[:, 2]) / 2, (rois[:, 1] + rois[:, 3]) / 2
    hw, hh = (rois[:, 2] - rois[:, 0]) * 0.75, (rois[:, 3] - rois[:, 1]) * 0.75
    ctx = np.stack([np.clip(cx - hw, 0, w), np.clip(cy - hh, 0, h), np.clip(cx + hw, 0, w), np.clip(cy + hh, 0, h)], 1)
    feed = {"image": rng.random((1, 3, h, w), dtype=np.float32), "rois": rois, "context_rois": ctx.astype(np.float32)}
    names = {i.name for i in sess.get_inputs()}
    if "disparity" in names:
        d = rng.uniform(0, 80 * scale, (1, 1, h, w)).astype(np.float32)
        d[d < 3] = 0
        feed["disparity"] = d
        feed["camera"] = np.array([721.54 * scale, 721.54 * scale, 609.56 * scale, 172.85 * scale, 0.54], np.float32)
        feed["plane"] = np.array([0, -1, 0, 1.65], np.float32)
    return feed


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 1.5, 2.0])
    ap.add_argument("--n", type=int, nargs="+", default=[100, 300, 1000, 2000])
    ap.add_argument("--reps", type=int, default=5)
    a = ap.parse_args()
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    print(f"| scale (H x W) | " + " | ".join(f"N={n}" for n in a.n) + " |")
    print("|---|" + "---|" * len(a.n))
    for s in a.scales:
        row = []
        for n in a.n:
            feed = feed_for(sess, s, n, rng)
            sess.run(None, feed)
            ts = []
            for _ in range(a.reps):
                t = time.perf_counter()
                sess.run(None, feed)
                ts.append((time.perf_counter() - t) * 1000)
            row.append(f"{statistics.median(ts):.0f}")
        print(f"| {s} ({round(375 * s)} x {round(1242 * s)}) | " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
