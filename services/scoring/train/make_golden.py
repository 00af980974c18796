"""Golden outputs of the tiny test models on the bundled KITTI frame, computed the way training feeds the
network (PyTorch bilinear upscale, context boxes grown 1.5x and clipped), run with onnxruntime.

    python make_golden.py   # writes ../tests/data/golden-tiny.json

The Rust test `golden.rs` feeds the same frame and boxes through `Scorer` and compares the raw outputs:
it checks the Rust image preparation, box scaling and ONNX Runtime plumbing against the Python side.
"""
import json
import os

import numpy as np
import onnxruntime as ort
import torch
import torch.nn.functional as F
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.join(HERE, "..", "..", "..")
FRAME = os.path.join(REPO, "deploy", "sample", "kitti", "object", "training")
OUT = os.path.join(HERE, "..", "tests", "data", "golden-tiny.json")

BOXES = [  # x1, y1, x2, y2 in original pixels
    [100.0, 150.0, 260.0, 260.0],
    [600.5, 170.25, 690.0, 230.0],
    [0.0, 120.0, 80.0, 374.0],
    [1100.0, 160.0, 1241.0, 250.0],
]
SCALE = 1.5
PLANE = [0.0, -1.0, 0.0, 1.65]


def context(b, w, h, f=1.5):
    cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
    hw, hh = (b[2] - b[0]) / 2 * f, (b[3] - b[1]) / 2 * f
    c = lambda v, hi: min(max(v, 0.0), hi)
    return [c(cx - hw, w - 1), c(cy - hh, h - 1), c(cx + hw, w - 1), c(cy + hh, h - 1)]


def calib_p2():
    for line in open(os.path.join(FRAME, "calib", "000107.txt")):
        if line.startswith("P2:"):
            return [float(v) for v in line.split()[1:13]]
    raise SystemExit("no P2")


def main():
    img = np.asarray(Image.open(os.path.join(FRAME, "image_2", "000107.png")).convert("RGB"), dtype=np.float32)
    h, w = img.shape[:2]
    t = torch.from_numpy(img).permute(2, 0, 1)[None] / 255.0
    up = F.interpolate(t, scale_factor=SCALE, mode="bilinear", align_corners=False).numpy()
    rois = np.array(BOXES, np.float32) * SCALE
    ctx = np.array([context(b, w, h) for b in BOXES], np.float32) * SCALE
    # A slanted disparity field (rows nearer the bottom have larger disparity), nearest-resized and x s.
    disp = (5.0 + 40.0 * np.arange(h, dtype=np.float32)[:, None] / h) * np.ones((1, w), np.float32)
    oh, ow = up.shape[2], up.shape[3]
    ys = np.minimum(((np.arange(oh) + 0.5) / SCALE).astype(int), h - 1)
    xs = np.minimum(((np.arange(ow) + 0.5) / SCALE).astype(int), w - 1)
    disp_up = (disp[ys][:, xs] * SCALE)[None, None].astype(np.float32)
    p2 = calib_p2()
    p3_tx = None
    for line in open(os.path.join(FRAME, "calib", "000107.txt")):
        if line.startswith("P3:"):
            p3 = [float(v) for v in line.split()[1:13]]
            p3_tx = p3[3]
    baseline = (p2[3] - p3_tx) / p2[0]
    cam = np.array([p2[0] * SCALE, p2[5] * SCALE, p2[2] * SCALE, p2[6] * SCALE, baseline], np.float32)
    out = {"scale": SCALE, "boxes": BOXES, "models": {}}
    for name in ("tiny-rgb.onnx", "tiny-rgbhha.onnx"):
        s = ort.InferenceSession(os.path.join(HERE, "..", "tests", "data", name))
        feeds = {"image": up.astype(np.float32), "rois": rois, "context_rois": ctx}
        if "hha" in name:
            feeds.update({"disparity": disp_up, "camera": cam, "plane": np.array(PLANE, np.float32)})
        res = s.run(["cls_prob", "box_deltas", "orientation"], feeds)
        out["models"][name] = {k: v.reshape(-1).tolist() for k, v in zip(["cls_prob", "box_deltas", "orientation"], res)}
    with open(OUT, "w") as f:
        json.dump(out, f)
    print("wrote", OUT)


if __name__ == "__main__":
    main()
