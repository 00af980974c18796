"""Tiny ONNX models for the Rust stage's tests (random weights, fixed seed).

    python make_test_models.py [--out ../tests/data]

writes tiny-rgb.onnx, tiny-rgbhha.onnx (the full `prop3d-scoring-v1` contract, a 2-conv backbone) and
bad-contract.onnx (tiny-rgb with its first output named `scores` instead of `cls_prob`).
"""
import argparse
import os

import onnx
import torch

from model import build_tiny
from onnx_io import check_against_torch, export


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "data"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    for channels, name, version, outs in (
        ("rgb", "tiny-rgb.onnx", "tiny-rgb-test", ("cls_prob", "box_deltas", "orientation")),
        ("rgb-hha", "tiny-rgbhha.onnx", "tiny-rgbhha-test", ("cls_prob", "box_deltas", "orientation")),
        ("rgb", "bad-contract.onnx", "bad-contract-test", ("scores", "box_deltas", "orientation")),
    ):
        torch.manual_seed(1234)
        net = build_tiny(channels)
        # make the outputs depend visibly on the input (random, but not all-equal probabilities)
        with torch.no_grad():
            net.cls.weight.normal_(0, 0.5)
            net.box.weight.normal_(0, 0.1)
            net.ori.weight.normal_(0, 0.5)
        path = os.path.join(a.out, name)
        export(net, channels, path, version, 1.0, output_names=outs, extra_meta={"prop3d.test": "random weights"})
        diffs = check_against_torch(net, channels, path)
        m = onnx.load(path)
        print(f"{path}: {os.path.getsize(path)} bytes, inputs {[i.name for i in m.graph.input]}, "
              f"outputs {[o.name for o in m.graph.output]}, max |torch - ort| {max(diffs):.2e}")


if __name__ == "__main__":
    main()
