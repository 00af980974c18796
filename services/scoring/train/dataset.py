"""KITTI frames, cached 3DOP proposals and RoI sampling for the scoring network.

Frame data (loaded once, kept in memory): the left image (uint8), the Car/Pedestrian/Cyclist ground truth
(label_2_partial where present, else label_2), P2/P3, the real 3DOP proposals cached by `prop3d proposals`
(stereo where the frame has image_3, lidar otherwise), with their labels and box targets precomputed, and
for the rgb-hha model the disparity (our SGM disparity for stereo frames, the projected LIDAR otherwise) and
the ground plane (planes/ID.txt for 000000-000009, else a RANSAC fit to the LIDAR, else [0,-1,0,1.65]).
"""
import math
import os

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

KITTI = os.environ.get("KITTI_OBJECT", "/work/shared/data/kitti/object/training")
CACHE = os.environ.get("SCORING_CACHE", "/work/scoring-cache")
CLS_ID = {"Car": 1, "Pedestrian": 2, "Cyclist": 3}
FG_IOU, BG_IOU = 0.5, 0.3
DEFAULT_PLANE = np.array([0.0, -1.0, 0.0, 1.65])
# 3DOP class templates (h, w, l): deploy/models/proposals-templates-v1.toml, the per-class clusters
TEMPLATES = {
    1: [(1.5224, 1.6190, 3.8891), (1.5032, 1.3870, 2.6538), (2.0700, 1.8061, 4.6612)],
    2: [(1.7628, 0.5891, 0.8720), (1.7405, 0.6900, 0.5233), (1.8486, 0.7335, 1.0951)],
    3: [(1.6698, 0.4082, 1.6595), (1.7605, 0.6062, 1.8042), (1.6609, 0.8729, 1.9643)],
}


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def read_calib(path):
    c = {}
    for line in open(path):
        if ":" in line:
            k, v = line.split(":", 1)
            vals = [float(x) for x in v.split()]
            c[k.strip()] = np.array(vals)
    p2 = c["P2"].reshape(3, 4)
    p3 = c["P3"].reshape(3, 4)
    out = {"P2": p2, "P3": p3}
    if "R0_rect" in c:
        out["R0"] = c["R0_rect"].reshape(3, 3)
    if "Tr_velo_to_cam" in c:
        out["Tr"] = c["Tr_velo_to_cam"].reshape(3, 4)
    out["fx"], out["fy"], out["cx"], out["cy"] = p2[0, 0], p2[1, 1], p2[0, 2], p2[1, 2]
    out["baseline"] = (p2[0, 3] - p3[0, 3]) / p2[0, 0]
    return out


def read_boxes(path, classes=CLS_ID):
    """KITTI label / result lines -> dict of arrays (cls, box2d [x1 y1 x2 y2], dims [h w l], loc [x y z], ry, alpha)."""
    cls, b2, dims, loc, ry, alpha = [], [], [], [], [], []
    if os.path.exists(path):
        for line in open(path):
            f = line.split()
            if len(f) < 15 or f[0] not in classes:
                continue
            cls.append(classes[f[0]])
            alpha.append(float(f[3]))
            b2.append([float(x) for x in f[4:8]])
            dims.append([float(x) for x in f[8:11]])
            loc.append([float(x) for x in f[11:14]])
            ry.append(float(f[14]))
    n = len(cls)
    return {
        "cls": np.array(cls, np.int64).reshape(n),
        "box2d": np.array(b2, np.float64).reshape(n, 4),
        "dims": np.array(dims, np.float64).reshape(n, 3),
        "loc": np.array(loc, np.float64).reshape(n, 3),
        "ry": np.array(ry, np.float64).reshape(n),
        "alpha": np.array(alpha, np.float64).reshape(n),
    }


def iou_matrix(a, b):
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    x1 = np.maximum(a[:, None, 0], b[None, :, 0])
    y1 = np.maximum(a[:, None, 1], b[None, :, 1])
    x2 = np.minimum(a[:, None, 2], b[None, :, 2])
    y2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    aa = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    ab = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(aa[:, None] + ab[None, :] - inter, 1e-9)


def project_boxes(p2, dims, loc, ry, w, h):
    """2D boxes (clipped to the image) of KITTI 3D boxes; rows behind the camera get a zero box."""
    n = len(dims)
    if n == 0:
        return np.zeros((0, 4))
    hh, ww, ll = dims[:, 0:1], dims[:, 1:2], dims[:, 2:3]
    xs = np.concatenate([ll, ll, -ll, -ll, ll, ll, -ll, -ll], 1) / 2
    zs = np.concatenate([ww, -ww, -ww, ww, ww, -ww, -ww, ww], 1) / 2
    ys = np.concatenate([np.zeros_like(hh)] * 4 + [-hh] * 4, 1)
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    X = c * xs + s * zs + loc[:, 0:1]
    Y = ys + loc[:, 1:2]
    Z = -s * xs + c * zs + loc[:, 2:3]
    Zc = np.maximum(Z, 0.1)
    u = (p2[0, 0] * X + p2[0, 1] * Y + p2[0, 2] * Z + p2[0, 3]) / (p2[2, 0] * X + p2[2, 1] * Y + p2[2, 2] * Zc + p2[2, 3])
    v = (p2[1, 0] * X + p2[1, 1] * Y + p2[1, 2] * Z + p2[1, 3]) / (p2[2, 0] * X + p2[2, 1] * Y + p2[2, 2] * Zc + p2[2, 3])
    b = np.stack([u.min(1), v.min(1), u.max(1), v.max(1)], 1)
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
    bad = (Z.max(1) < 0.5) | (b[:, 2] - b[:, 0] < 2) | (b[:, 3] - b[:, 1] < 2)
    b[bad] = 0
    return b


def box_deltas(p_dims, p_loc, p_ry, g_dims, g_loc):
    """The contract's parametrisation (paper Sec. 4.2): [n, 6] tx ty tz th tw tl."""
    ph, pw, pl = p_dims[:, 0], p_dims[:, 1], p_dims[:, 2]
    ex = pl * np.abs(np.cos(p_ry)) + pw * np.abs(np.sin(p_ry))
    ey = ph
    ez = pl * np.abs(np.sin(p_ry)) + pw * np.abs(np.cos(p_ry))
    pc = p_loc.copy()
    pc[:, 1] -= ph / 2
    gc = g_loc.copy()
    gc[:, 1] -= g_dims[:, 0] / 2
    return np.stack([
        (gc[:, 0] - pc[:, 0]) / ex, (gc[:, 1] - pc[:, 1]) / ey, (gc[:, 2] - pc[:, 2]) / ez,
        np.log(g_dims[:, 0] / ph), np.log(g_dims[:, 1] / pw), np.log(g_dims[:, 2] / pl),
    ], 1)


def label_rois(b2, p_dims, p_loc, p_ry, gt):
    """labels (0 bg, k fg, -1 ignore), deltas [n,6], orientation targets [n,2] for rois b2 against gt."""
    n = len(b2)
    labels = np.zeros(n, np.int64)
    deltas = np.zeros((n, 6))
    ori = np.zeros((n, 2))
    if len(gt["cls"]) == 0:
        return labels, deltas, ori
    iou = iou_matrix(b2, gt["box2d"])
    best = iou.argmax(1)
    bi = iou[np.arange(n), best]
    fg = bi >= FG_IOU
    labels[(bi >= BG_IOU) & ~fg] = -1
    labels[fg] = gt["cls"][best[fg]]
    valid = (b2[:, 2] - b2[:, 0] > 1) & (b2[:, 3] - b2[:, 1] > 1)
    labels[~valid] = -1
    if fg.any() and p_dims is not None:
        g = best[fg]
        deltas[fg] = box_deltas(p_dims[fg], p_loc[fg], p_ry[fg], gt["dims"][g], gt["loc"][g])
        ori[fg, 0] = np.cos(gt["alpha"][g])
        ori[fg, 1] = np.sin(gt["alpha"][g])
    return labels, deltas, ori


def fit_plane_ransac(pts, rng, iters=200, thr=0.1):
    """pts [n,3] in rect. camera coords -> (a,b,c,d), normal up (b < 0), or None."""
    cand = pts[(pts[:, 2] > 3) & (pts[:, 2] < 40) & (pts[:, 1] > 0.8) & (np.abs(pts[:, 0]) < 15)]
    if len(cand) < 100:
        return None
    best, best_n = None, 0
    for _ in range(iters):
        s = cand[rng.choice(len(cand), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        if np.linalg.norm(n) < 1e-6:
            continue
        n /= np.linalg.norm(n)
        if n[1] > 0:
            n = -n
        if n[1] > -0.9:
            continue
        d = -n @ s[0]
        cnt = (np.abs(cand @ n + d) < thr).sum()
        if cnt > best_n:
            best, best_n = np.append(n, d), cnt
    if best is None:
        return None
    inl = cand[np.abs(cand @ best[:3] + best[3]) < thr]
    c = inl.mean(0)
    _, _, vt = np.linalg.svd(inl - c)
    n = vt[2] / np.linalg.norm(vt[2])
    if n[1] > 0:
        n = -n
    return np.append(n, -n @ c)


def lidar_rect(calib, fid):
    path = os.path.join(KITTI, "velodyne", fid + ".bin")
    if not os.path.exists(path) or "Tr" not in calib:
        return None
    v = np.fromfile(path, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    cam = v @ calib["Tr"][:, :3].T + calib["Tr"][:, 3]
    return cam @ calib["R0"].T


def lidar_disparity(calib, pts, w, h):
    """Sparse disparity image (fx * baseline / z) of the LIDAR points, nearest point per pixel."""
    disp = np.zeros((h, w), np.float32)
    p = pts[pts[:, 2] > 1.0]
    p2 = calib["P2"]
    uvw = p @ p2[:, :3].T + p2[:, 3]
    u = np.round(uvw[:, 0] / uvw[:, 2]).astype(int)
    v = np.round(uvw[:, 1] / uvw[:, 2]).astype(int)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, z = u[ok], v[ok], p[ok, 2]
    order = np.argsort(-z)  # far first, near overwrites
    disp[v[order], u[order]] = (calib["fx"] * calib["baseline"] / z[order]).astype(np.float32)
    return disp


class Frame:
    def __init__(self, fid, need_depth=False, rng=None):
        rng = rng or np.random.default_rng(0)
        self.fid = fid
        img = Image.open(os.path.join(KITTI, "image_2", fid + ".png")).convert("RGB")
        self.image = torch.from_numpy(np.asarray(img).copy()).permute(2, 0, 1).contiguous()  # uint8 [3,H,W]
        self.h, self.w = self.image.shape[1], self.image.shape[2]
        self.calib = read_calib(os.path.join(KITTI, "calib", fid + ".txt"))
        lp = os.path.join(KITTI, "label_2_partial", fid + ".txt")
        if not os.path.exists(lp):
            lp = os.path.join(KITTI, "label_2", fid + ".txt")
        self.gt = read_boxes(lp)
        self.stereo = os.path.exists(os.path.join(KITTI, "image_3", fid + ".png"))
        self.mode = "stereo" if self.stereo else "lidar"
        pp = os.path.join(CACHE, "props_" + self.mode, fid + ".txt")
        P = read_boxes(pp)
        P["box2d"][:, [0, 2]] = np.clip(P["box2d"][:, [0, 2]], 0, self.w)
        P["box2d"][:, [1, 3]] = np.clip(P["box2d"][:, [1, 3]], 0, self.h)
        self.props = P
        self.p_labels, self.p_deltas, self.p_ori = label_rois(P["box2d"], P["dims"], P["loc"], P["ry"], self.gt)
        self.disparity = None
        self.plane = DEFAULT_PLANE.copy()
        self.plane_src = "default"
        if need_depth:
            self._load_depth(fid, rng)

    def _load_depth(self, fid, rng):
        cached = os.path.join(CACHE, "hha-inputs", fid + ".npz")
        if os.path.exists(cached):
            z = np.load(cached)
            self.plane, self.plane_src, self.disp_src = z["plane"], str(z["plane_src"]), str(z["disp_src"])
            self.disparity = torch.from_numpy(z["disparity"])
            return
        if True:
            pts = lidar_rect(self.calib, fid)
            plane_file = os.path.join(KITTI, "planes", fid + ".txt")
            if os.path.exists(plane_file):
                self.plane = np.array([float(x) for x in open(plane_file).read().split()[-4:]])
                self.plane_src = "file"
            elif pts is not None:
                pl = fit_plane_ransac(pts, rng)
                if pl is not None:
                    self.plane, self.plane_src = pl, "ransac"
            if self.stereo:
                d = np.asarray(Image.open(os.path.join(CACHE, "disp", fid + ".png"))).astype(np.float32) / 256.0
                self.disp_src = "sgm"
            elif pts is not None:
                d = lidar_disparity(self.calib, pts, self.w, self.h)
                self.disp_src = "lidar"
            else:
                d = np.zeros((self.h, self.w), np.float32)
                self.disp_src = "none"
            self.disparity = torch.from_numpy(d)
            os.makedirs(os.path.dirname(cached), exist_ok=True)
            np.savez_compressed(cached, plane=self.plane, plane_src=self.plane_src, disp_src=self.disp_src, disparity=d)


def jittered_gt(frame, rng, per_gt=12):
    """3DOP-style proposals around each ground-truth object: a class template, yaw 0 or 90 deg, jittered."""
    gt = frame.gt
    dims, loc, ry = [], [], []
    for i in range(len(gt["cls"])):
        k = gt["cls"][i]
        gx, gy, gz = gt["loc"][i]
        g_ry = gt["ry"][i]
        near = 0.0 if abs(math.cos(g_ry)) >= abs(math.sin(g_ry)) else math.pi / 2
        size = TEMPLATES[k][0][2] if k == 1 else 1.0
        for _ in range(per_gt):
            t = TEMPLATES[k][rng.integers(3)]
            yaw = near if rng.random() < 0.8 else (math.pi / 2 - near)
            dx, dz = rng.normal(0, 0.12 * size, 2) * np.array([1.0, 1.0 + gz / 20.0])
            dims.append(t)
            loc.append((gx + dx, gy + rng.normal(0, 0.05), gz + dz))
            ry.append(yaw)
    n = len(dims)
    dims = np.array(dims).reshape(n, 3)
    loc = np.array(loc).reshape(n, 3)
    ry = np.array(ry).reshape(n)
    b2 = project_boxes(frame.calib["P2"], dims, loc, ry, frame.w, frame.h)
    return b2, dims, loc, ry


def random_boxes(frame, rng, n=64):
    cx = rng.uniform(0, frame.w, n)
    cy = rng.uniform(frame.h * 0.25, frame.h, n)
    bh = np.exp(rng.uniform(math.log(15), math.log(250), n))
    bw = bh * np.exp(rng.uniform(math.log(0.3), math.log(3.0), n))
    b = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1)
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, frame.w)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, frame.h)
    return b


def grow_np(b, f, w, h):
    cx, cy = (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2
    hw, hh = (b[:, 2] - b[:, 0]) / 2 * f, (b[:, 3] - b[:, 1]) / 2 * f
    return np.stack([np.clip(cx - hw, 0, w), np.clip(cy - hh, 0, h), np.clip(cx + hw, 0, w), np.clip(cy + hh, 0, h)], 1)


def sample_rois(frame, rng, n_rois=128, fg_frac=0.25):
    """Image-centric sampling: n_rois RoIs, up to fg_frac foreground (half real proposals, half jittered GT)."""
    P = frame.props
    jb, jd, jl, jr = jittered_gt(frame, rng)
    j_lab, j_del, j_ori = label_rois(jb, jd, jl, jr, frame.gt)
    rb = random_boxes(frame, rng)
    r_lab, _, _ = label_rois(rb, None, None, None, frame.gt)
    r_lab[r_lab > 0] = -1  # random boxes: background only

    boxes = np.concatenate([P["box2d"], jb, rb])
    labels = np.concatenate([frame.p_labels, j_lab, r_lab])
    deltas = np.concatenate([frame.p_deltas, j_del, np.zeros((len(rb), 6))])
    ori = np.concatenate([frame.p_ori, j_ori, np.zeros((len(rb), 2))])
    src = np.concatenate([np.zeros(len(P["box2d"]), int), np.ones(len(jb), int), np.full(len(rb), 2)])

    n_fg = int(n_rois * fg_frac)
    fg_real = np.flatnonzero((labels > 0) & (src == 0))
    fg_jit = np.flatnonzero((labels > 0) & (src == 1))
    k_real = min(len(fg_real), n_fg // 2)
    fg = np.concatenate([rng.choice(fg_real, k_real, replace=False) if k_real else np.zeros(0, int),
                         rng.choice(fg_jit, min(len(fg_jit), n_fg - k_real), replace=False) if len(fg_jit) else np.zeros(0, int)])
    n_bg = n_rois - len(fg)
    bg_prop = np.flatnonzero((labels == 0) & (src != 2))
    bg_rand = np.flatnonzero((labels == 0) & (src == 2))
    k_rand = min(len(bg_rand), n_bg // 4)
    bg = np.concatenate([rng.choice(bg_rand, k_rand, replace=False),
                         rng.choice(bg_prop, min(len(bg_prop), n_bg - k_rand), replace=False)]).astype(int)
    idx = np.concatenate([fg, bg]).astype(int)
    return boxes[idx], labels[idx], deltas[idx], ori[idx]


def make_inputs(frame, scale, flip, boxes, deltas=None, ori=None, with_image=True):
    """Upscaled (and optionally mirrored) network inputs and the matching targets."""
    h, w = round(frame.h * scale), round(frame.w * scale)
    img = frame.image.float().div(255.0).unsqueeze(0) if with_image else None
    if with_image and scale != 1.0:
        img = F.interpolate(img, size=(h, w), mode="bilinear", align_corners=False)
    sx, sy = w / frame.w, h / frame.h
    b = boxes.copy()
    b[:, [0, 2]] *= sx
    b[:, [1, 3]] *= sy
    c = frame.calib
    cam = np.array([c["fx"] * sx, c["fy"] * sy, c["cx"] * sx, c["cy"] * sy, c["baseline"]])
    plane = frame.plane.copy()
    if deltas is not None:
        deltas = deltas.copy()
        ori = ori.copy()
    if flip:
        if with_image:
            img = img.flip(3)
        b = np.stack([w - b[:, 2], b[:, 1], w - b[:, 0], b[:, 3]], 1)
        cam[2] = (w - 1) - cam[2]
        plane[0] = -plane[0]
        if deltas is not None:
            deltas[:, 0] = -deltas[:, 0]  # x -> -x
            ori[:, 0] = -ori[:, 0]  # alpha -> pi - alpha
    ctx = grow_np(b, 1.5, w, h)
    out = {
        "image": img,
        "rois": torch.from_numpy(b).float(),
        "context_rois": torch.from_numpy(ctx).float(),
    }
    if frame.disparity is not None and with_image:
        d = frame.disparity[None, None]
        if scale != 1.0:
            d = F.interpolate(d, size=(h, w), mode="nearest") * sx
        if flip:
            d = d.flip(3)
        out["disparity"] = d.contiguous()
        out["camera"] = torch.from_numpy(cam).float()
        out["plane"] = torch.from_numpy(plane).float()
    if deltas is not None:
        out["deltas"] = torch.from_numpy(deltas).float()
        out["ori"] = torch.from_numpy(ori).float()
    return out


def read_ids(path):
    return [l.strip() for l in open(path) if l.strip()]


def available_ids(split):
    """ids of the split file that exist among our frames."""
    have = {f[:-4] for f in os.listdir(os.path.join(KITTI, "image_2"))}
    return [i for i in read_ids(os.path.join(KITTI, "..", "ImageSets_3DOP", split + ".txt")) if i in have]
