"""Export a trained model.pt to the `prop3d-scoring-v1` ONNX contract and check it against torch.

    python export.py --ckpt /work/scoring-cache/runs/rgb/model.pt --out ../../../deploy/models/scoring-rgb-v1.onnx \
        --version scoring-rgb-v1

The check runs torch and onnxruntime on a real val frame (its image and its cached 3DOP proposals, the
first 300, at the train scale) and prints the max abs difference of each output.
"""
import argparse
import hashlib
import os

import numpy as np
import torch

from dataset import Frame, available_ids, make_inputs
from model import build_full, build_two_stream
from onnx_io import check_against_torch, export


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--train-scale", type=float, default=None, help="default: middle of the training scales")
    ap.add_argument("--check-frame", default=None, help="val frame for the torch/onnxruntime check")
    a = ap.parse_args()
    ck = torch.load(a.ckpt, map_location="cpu", weights_only=False)
    cfg = ck["config"]
    ch = cfg["channels"]
    if cfg.get("two_stream"):
        net = build_two_stream(None, freeze_upto=0, fc=cfg.get("fc", 128))
    else:
        net = build_full(ch, None, freeze_upto=0, fc=cfg.get("fc", 256))
    net.load_state_dict(ck["state_dict"])
    net.eval()
    scales = cfg.get("scales", [1.0, 2.0])
    ts = a.train_scale if a.train_scale is not None else (min(scales) + max(scales)) / 2
    export(net, ch, a.out, a.version, ts)
    fid = a.check_frame or next(i for i in available_ids("val") if os.path.exists(
        os.path.join(os.environ.get("KITTI_OBJECT", "/work/shared/data/kitti/object/training"), "image_3", i + ".png")))
    f = Frame(fid, need_depth=ch == "rgb-hha")
    x = make_inputs(f, ts, False, f.props["box2d"][:300])
    args = (x["image"], x["rois"], x["context_rois"])
    if ch == "rgb-hha":
        args += (x["disparity"], x["camera"], x["plane"])
    diffs = check_against_torch(net, ch, a.out, args)
    sha = hashlib.sha256(open(a.out, "rb").read()).hexdigest()
    print(f"{a.out}: {os.path.getsize(a.out)} bytes, sha256 {sha}")
    print(f"check on frame {fid} (scale {ts}, N {len(args[1])}): max |torch - onnxruntime| "
          f"cls_prob {diffs[0]:.2e}, box_deltas {diffs[1]:.2e}, orientation {diffs[2]:.2e}")


if __name__ == "__main__":
    main()
