"""Split a `prop3d-scoring-v1` model at its two RoiAlign nodes into a backbone and a head file.

    python split_roi_align.py MODEL.onnx          # writes MODEL.backbone.onnx and MODEL.head.onnx beside it

Why: ONNX Runtime's CPU RoiAlign walks the NCHW feature map one channel at a time with scalar code; on the
shipped RGB network it is ~27 % of the scoring stage's CPU (300 proposals, 1242x375). The Rust stage
pools the backbone's features itself (channels-last, vectorised, `services/scoring/src/roi_align.rs`) and
feeds the pooled features to the head. The weights are not touched: the pair computes what MODEL computes,
up to the summation order of the pooling (checked below, and in the Rust tests).

The backbone (`prop3d.contract` = `prop3d-scoring-v1-backbone`) keeps MODEL's image inputs (`image`, and
for `rgb-hha` models `disparity`, `camera`, `plane`) and has one output, `features` [1, C, Hf, Wf]. Its
metadata also names the head file (`prop3d.head`, relative to the backbone) and the RoiAlign the stage
must apply (`prop3d.roi_align` = "output_h,output_w,spatial_scale,sampling_ratio,mode"). The head
(`prop3d.contract` = `prop3d-scoring-v1-head`) takes `pooled` and `context_pooled` [N, C, Ho, Wo] and has
MODEL's three outputs. Only the standard library, onnx and (for the check) onnxruntime + numpy are used.
"""
import argparse
import hashlib
import os

import numpy as np
import onnx
from onnx import TensorProto, helper


def attr(node, name):
    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return None


def prune(model, outputs):
    """Keeps the nodes, inputs and initializers that `outputs` need."""
    g = model.graph
    need = set(outputs)
    keep = []
    for n in reversed(list(g.node)):
        if any(o in need for o in n.output):
            keep.append(n)
            need.update(n.input)
    keep.reverse()
    del g.node[:]
    g.node.extend(keep)
    ins = [i for i in g.input if i.name in need]
    del g.input[:]
    g.input.extend(ins)
    inits = [i for i in g.initializer if i.name in need]
    del g.initializer[:]
    g.initializer.extend(inits)
    outs = [o for o in g.output if o.name in outputs]
    del g.output[:]
    g.output.extend(outs)


def set_meta(model, **kv):
    keep = [p for p in model.metadata_props if p.key not in kv]
    del model.metadata_props[:]
    model.metadata_props.extend(keep)
    for k, v in kv.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))


def split(src):
    m = onnx.load(src)
    meta = {p.key: p.value for p in m.metadata_props}
    if meta.get("prop3d.contract") != "prop3d-scoring-v1":
        raise SystemExit(f"{src}: prop3d.contract is {meta.get('prop3d.contract')!r}, expected prop3d-scoring-v1")
    ra = [n for n in m.graph.node if n.op_type == "RoiAlign"]
    if len(ra) != 2:
        raise SystemExit(f"{src}: {len(ra)} RoiAlign nodes, expected 2 (proposal and context)")
    feat = ra[0].input[0]
    if ra[1].input[0] != feat:
        raise SystemExit(f"{src}: the two RoiAlign nodes pool different tensors")
    # Which one pools `rois` and which `context_rois`: follow each node's box input back to a graph input.
    producers = {o: n for n in m.graph.node for o in n.output}

    def reaches(t, found, seen):
        if t in seen:
            return
        seen.add(t)
        if t in ("rois", "context_rois"):
            found.add(t)
        n = producers.get(t)
        for i in (n.input if n is not None else []):
            reaches(i, found, seen)

    reach = []
    for n in ra:
        found = set()
        reaches(n.input[1], found, set())
        reach.append(found)
    # The batch indices may come from the shape of `rois`, so a node's boxes can reach both inputs; the
    # context node is the one that reaches `context_rois`.
    ctx_nodes = [n for n, f in zip(ra, reach) if "context_rois" in f]
    if len(ctx_nodes) != 1 or "rois" not in reach[ra.index(next(n for n in ra if n is not ctx_nodes[0]))]:
        raise SystemExit(f"{src}: cannot tell which RoiAlign pools `rois` and which `context_rois`")
    which = {"context_rois": ctx_nodes[0], "rois": next(n for n in ra if n is not ctx_nodes[0])}
    spec = []
    for n in ra:
        mode = attr(n, "mode")
        mode = mode.decode() if isinstance(mode, bytes) else (mode or "avg")
        ctm = attr(n, "coordinate_transformation_mode")
        ctm = ctm.decode() if isinstance(ctm, bytes) else (ctm or "half_pixel")
        spec.append((attr(n, "output_height"), attr(n, "output_width"), attr(n, "spatial_scale"),
                     attr(n, "sampling_ratio"), mode, ctm))
    if spec[0] != spec[1]:
        raise SystemExit(f"{src}: the two RoiAlign nodes differ: {spec}")
    oh, ow, scale, ratio, mode, ctm = spec[0]
    if mode != "avg" or ctm != "half_pixel" or not ratio or ratio <= 0:
        raise SystemExit(f"{src}: RoiAlign {spec[0]}: only mode avg, half_pixel and a fixed sampling ratio are supported")
    # Channel count of the pooled tensor, from shape inference.
    inferred = onnx.shape_inference.infer_shapes(m)
    chans = None
    for vi in list(inferred.graph.value_info) + list(inferred.graph.output):
        if vi.name == feat:
            d = vi.type.tensor_type.shape.dim
            if len(d) == 4 and d[1].dim_value:
                chans = d[1].dim_value
    if chans is None:
        raise SystemExit(f"{src}: the channel count of `{feat}` is not known from shape inference")

    base = src[:-5] if src.endswith(".onnx") else src
    head_path, bb_path = base + ".head.onnx", base + ".backbone.onnx"
    version = meta.get("prop3d.version", "")

    head = onnx.load(src)
    for n in head.graph.node:
        for k, x in enumerate(n.input):
            if x == which["rois"].output[0]:
                n.input[k] = "pooled"
            elif x == which["context_rois"].output[0]:
                n.input[k] = "context_pooled"
    prune(head, ["cls_prob", "box_deltas", "orientation"])
    for name in ("pooled", "context_pooled"):
        head.graph.input.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", chans, oh, ow]))
    set_meta(head, **{"prop3d.contract": "prop3d-scoring-v1-head", "prop3d.version": version})
    onnx.checker.check_model(head)
    onnx.save(head, head_path)
    head_sha = hashlib.sha256(open(head_path, "rb").read()).hexdigest()

    bb = onnx.load(src)
    bb.graph.node.append(helper.make_node("Identity", [feat], ["features"], name="prop3d_features"))
    bb.graph.output.insert(0, helper.make_tensor_value_info("features", TensorProto.FLOAT, [1, chans, "Hf", "Wf"]))
    prune(bb, ["features"])
    set_meta(bb, **{
        "prop3d.contract": "prop3d-scoring-v1-backbone",
        "prop3d.head": os.path.basename(head_path),
        "prop3d.head_sha256": head_sha,
        "prop3d.roi_align": f"{oh},{ow},{scale!r},{ratio},avg",
    })
    onnx.checker.check_model(bb)
    onnx.save(bb, bb_path)
    return bb_path, head_path, (oh, ow, scale, ratio)


def roi_align(feat, boxes, oh, ow, scale, ratio):
    """numpy RoiAlign (avg, half_pixel), as ONNX Runtime's CPU kernel computes it."""
    c, h, w = feat.shape[1:]
    out = np.zeros((len(boxes), c, oh, ow), np.float32)
    for r, (x1, y1, x2, y2) in enumerate(boxes):
        sx, sy = x1 * scale - 0.5, y1 * scale - 0.5
        bw, bh = (x2 * scale - 0.5 - sx) / ow, (y2 * scale - 0.5 - sy) / oh
        for ph in range(oh):
            for pw in range(ow):
                acc = np.zeros(c, np.float32)
                for iy in range(ratio):
                    y = sy + ph * bh + (iy + 0.5) * bh / ratio
                    for ix in range(ratio):
                        x = sx + pw * bw + (ix + 0.5) * bw / ratio
                        if y < -1.0 or y > h or x < -1.0 or x > w:
                            continue
                        y, x = max(y, 0.0), max(x, 0.0)
                        y0, x0 = int(y), int(x)
                        if y0 >= h - 1:
                            y0 = y1_ = h - 1
                            y = float(y0)
                        else:
                            y1_ = y0 + 1
                        if x0 >= w - 1:
                            x0 = x1_ = w - 1
                            x = float(x0)
                        else:
                            x1_ = x0 + 1
                        ly, lx = y - y0, x - x0
                        hy, hx = 1 - ly, 1 - lx
                        acc += (hy * hx * feat[0, :, y0, x0] + hy * lx * feat[0, :, y0, x1_]
                                + ly * hx * feat[0, :, y1_, x0] + ly * lx * feat[0, :, y1_, x1_])
                out[r, :, ph, pw] = acc / (ratio * ratio)
    return out


def check(src, bb_path, head_path, spec, n=40):
    """The pair (with the numpy RoiAlign) against MODEL on a random KITTI-sized input."""
    import onnxruntime as ort
    rng = np.random.default_rng(0)
    full = ort.InferenceSession(src, providers=["CPUExecutionProvider"])
    bb = ort.InferenceSession(bb_path, providers=["CPUExecutionProvider"])
    hd = ort.InferenceSession(head_path, providers=["CPUExecutionProvider"])
    h, w = 375, 1242
    x1 = rng.uniform(-20, w - 40, n)
    y1 = rng.uniform(-10, h - 30, n)
    rois = np.stack([x1, y1, x1 + rng.uniform(4, 300, n), y1 + rng.uniform(4, 200, n)], 1).astype(np.float32)
    ctx = (rois * 1.1).astype(np.float32)
    feed = {"image": rng.random((1, 3, h, w), dtype=np.float32), "rois": rois, "context_rois": ctx}
    names = {i.name for i in full.get_inputs()}
    if "disparity" in names:
        feed["disparity"] = rng.uniform(0, 80, (1, 1, h, w)).astype(np.float32)
        feed["camera"] = np.array([721.5, 721.5, 609.6, 172.9, 0.54], np.float32)
        feed["plane"] = np.array([0, -1, 0, 1.65], np.float32)
    want = full.run(["cls_prob", "box_deltas", "orientation"], feed)
    bb_feed = {k: v for k, v in feed.items() if k in {i.name for i in bb.get_inputs()}}
    (feat,) = bb.run(["features"], bb_feed)
    got = hd.run(["cls_prob", "box_deltas", "orientation"],
                 {"pooled": roi_align(feat, rois, *spec), "context_pooled": roi_align(feat, ctx, *spec)})
    err = max(float(np.abs(a - b).max()) for a, b in zip(want, got))
    print(f"check: max |MODEL - backbone+numpy RoiAlign+head| = {err:.2e} over {n} boxes")
    if err > 1e-4:
        raise SystemExit("the split pair does not compute what MODEL computes")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model")
    ap.add_argument("--no-check", action="store_true", help="skip the onnxruntime comparison")
    a = ap.parse_args()
    bb, hd, spec = split(a.model)
    for p in (bb, hd):
        print(f"{p}: {os.path.getsize(p)} bytes, sha256 {hashlib.sha256(open(p, 'rb').read()).hexdigest()}")
    if not a.no_check:
        check(a.model, bb, hd, spec)


if __name__ == "__main__":
    main()
