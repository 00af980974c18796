#!/usr/bin/env python3
"""OpenCV StereoSGBM baseline for the depth stage: speed on the bench pair and D1 / density on the
same KITTI frames as `prop3d depth-eval`, counted the same way (KITTI stereo 2015 devkit: a ground-truth
pixel is bad if its error is > 3 px and > 5 %, and a pixel without an estimate is bad).

    python3 -m venv /tmp/cvenv && /tmp/cvenv/bin/pip install opencv-python-headless numpy
    /tmp/cvenv/bin/python services/depth/tools/opencv_sgbm.py [--kitti DIR] [--iters 20]
"""
import argparse
import os
import time

import cv2
import numpy as np


def find_kitti():
    d = os.path.dirname(os.path.abspath(__file__))
    while True:
        cand = os.path.join(d, "shared", "data", "kitti")
        if os.path.isdir(os.path.join(cand, "object")):
            return cand
        parent = os.path.dirname(d)
        if parent == d:
            raise SystemExit("shared/data/kitti not found (pass --kitti)")
        d = parent


def gray(path):
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SystemExit(f"cannot read {path}")
    if img.ndim == 3:
        # Same luma weights as prop3d (BT.601): cv2 uses them too.
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img


def read_gt(path):
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16:
        raise SystemExit(f"{path}: not a 16-bit disparity PNG")
    return raw.astype(np.float32) / 256.0


def fill_holes(d):
    """KITTI devkit interpolateBackground (the same as prop3d's fill_holes)."""
    d = d.copy()
    h, w = d.shape
    for v in range(h):
        row = d[v]
        valid = row > 0
        if not valid.any():
            continue
        idx = np.flatnonzero(valid)
        # interior runs: min of the two neighbours
        for a, b in zip(idx[:-1], idx[1:]):
            if b - a > 1:
                row[a + 1:b] = min(row[a], row[b])
        row[:idx[0]] = row[idx[0]]
        row[idx[-1] + 1:] = row[idx[-1]]
    for u in range(w):
        col = d[:, u]
        idx = np.flatnonzero(col > 0)
        if len(idx) == 0:
            continue
        col[:idx[0]] = col[idx[0]]
        col[idx[-1] + 1:] = col[idx[-1]]
    return d


def d1(est, gt):
    m = gt > 0
    has = est > 0
    err = np.abs(est - gt)
    bad = m & (~has | ((err > 3.0) & (err > 0.05 * gt)))
    return int(bad.sum()), int(m.sum()), int(has.sum()), est.size


def matcher(mode, nd=128, bs=5):
    return cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=nd,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=mode,
    )


def compute(m, l, r):
    return m.compute(l, r).astype(np.float32) / 16.0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", default=None)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--split", default="val", choices=["train", "val", "all"])
    ap.add_argument("--speed-only", action="store_true", help="skip the accuracy tables")
    ap.add_argument("--threads", type=int, nargs="*", default=[1, 2])
    args = ap.parse_args()
    root = args.kitti or find_kitti()
    obj = os.path.join(root, "object", "training")
    modes = [("3WAY", cv2.STEREO_SGBM_MODE_SGBM_3WAY), ("SGBM(5 paths)", cv2.STEREO_SGBM_MODE_SGBM)]

    # Speed on the bench pair (object 000107, 1242x375, 128 disparities).
    l = gray(os.path.join(obj, "image_2", "000107.png"))
    r = gray(os.path.join(obj, "image_3", "000107.png"))
    print(f"OpenCV {cv2.__version__}, pair {l.shape[1]}x{l.shape[0]}, numDisparities 128, blockSize 5")
    for threads in args.threads:
        cv2.setNumThreads(threads)
        for name, mode in modes[:1]:
            m = matcher(mode)
            compute(m, l, r)
            t = []
            for _ in range(args.iters):
                t0 = time.perf_counter()
                m.compute(l, r)
                t.append((time.perf_counter() - t0) * 1e3)
            t.sort()
            print(f"speed {name} threads {threads}: p50 {t[len(t) // 2]:.1f} ms  p99 {t[-1]:.1f} ms  (n={len(t)})")
    cv2.setNumThreads(2)
    if args.speed_only:
        return

    # Accuracy.
    frames = []
    with open(os.path.join(root, "object", "stereo2015_to_object.txt")) as f:
        for line in f:
            if line.startswith("#") or not line.strip():
                continue
            sid, oid, split = line.split()
            if args.split in ("all", split):
                frames.append((f"object {oid}", os.path.join(obj, "image_2", oid + ".png"),
                               os.path.join(obj, "image_3", oid + ".png"),
                               os.path.join(obj, "disp_occ_0", oid + ".png")))
    s15 = os.path.join(root, "stereo2015")
    s12 = os.path.join(root, "stereo2012")
    extra = [
        ("stereo2015 000000_10", os.path.join(s15, "image_2/000000_10.png"), os.path.join(s15, "image_3/000000_10.png"),
         os.path.join(s15, "disp_occ_0/000000_10.png")),
        ("stereo2012 000070_10", os.path.join(s12, "image_0/000070_10.png"), os.path.join(s12, "image_1/000070_10.png"),
         os.path.join(s12, "disp_occ/000070_10.png")),
    ]
    print("| matcher | frames | D1 % (raw) | density % (raw) | D1 % (hole-filled) |")
    print("|---|---|---|---|---|")
    for name, mode in modes:
        m = matcher(mode)
        for label, group in ((f"object {args.split} split ({len(frames)})", frames),) + tuple((e[0], [e]) for e in extra):
            tot = np.zeros(4, np.int64)
            tot_f = np.zeros(4, np.int64)
            for _, lp, rp, gp in group:
                est = compute(m, gray(lp), gray(rp))
                gt = read_gt(gp)
                tot += d1(est, gt)
                tot_f += d1(fill_holes(est), gt)
            print(f"| OpenCV {name} | {label} | {100 * tot[0] / tot[1]:.2f} | {100 * tot[2] / tot[3]:.1f} | "
                  f"{100 * tot_f[0] / tot_f[1]:.2f} |")


if __name__ == "__main__":
    main()
