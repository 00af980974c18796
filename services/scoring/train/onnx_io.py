"""ONNX export with the `prop3d-scoring-v1` names, dynamic axes and metadata (../MODEL_CONTRACT.md)."""
import onnx
import torch

from model import CLASSES, ExportWrapper

CONTRACT = "prop3d-scoring-v1"
OPSET = 17


def dummy_inputs(channels, h=96, w=320, n=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(1, 3, h, w, generator=g)
    x1 = torch.rand(n, generator=g) * (w - 40)
    y1 = torch.rand(n, generator=g) * (h - 30)
    bw = 8 + torch.rand(n, generator=g) * 30
    bh = 8 + torch.rand(n, generator=g) * 25
    rois = torch.stack([x1, y1, x1 + bw, y1 + bh], dim=1)
    ctx = grow_boxes(rois, 1.5, w, h)
    if channels == "rgb":
        return (image, rois, ctx)
    disp = torch.rand(1, 1, h, w, generator=g) * 60.0
    disp[disp < 5.0] = 0.0
    camera = torch.tensor([721.5377 * w / 1242.0, 721.5377 * w / 1242.0, 609.5593 * w / 1242.0, 172.854 * h / 375.0, 0.54])
    plane = torch.tensor([0.0, -1.0, 0.0, 1.65])
    return (image, rois, ctx, disp, camera, plane)


def grow_boxes(b, f, w, h):
    """The contract's context_rois: grown f x about the centre, clipped to [0, w] x [0, h]."""
    cx = (b[:, 0] + b[:, 2]) * 0.5
    cy = (b[:, 1] + b[:, 3]) * 0.5
    hw = (b[:, 2] - b[:, 0]) * 0.5 * f
    hh = (b[:, 3] - b[:, 1]) * 0.5 * f
    return torch.stack(
        [(cx - hw).clamp(0, w), (cy - hh).clamp(0, h), (cx + hw).clamp(0, w), (cy + hh).clamp(0, h)], dim=1
    )


def export(net, channels, path, version, train_scale, output_names=("cls_prob", "box_deltas", "orientation"),
           extra_meta=None):
    net = net.eval()
    wrapper = ExportWrapper(net).eval()
    args = dummy_inputs(channels)
    input_names = ["image", "rois", "context_rois"]
    dyn = {"image": {2: "H", 3: "W"}, "rois": {0: "N"}, "context_rois": {0: "N"}}
    if channels == "rgb-hha":
        input_names += ["disparity", "camera", "plane"]
        dyn["disparity"] = {2: "H", 3: "W"}
    for o in output_names:
        dyn[o] = {0: "N"}
    with torch.no_grad():
        torch.onnx.export(
            wrapper, args, path, input_names=input_names, output_names=list(output_names), dynamic_axes=dyn,
            opset_version=OPSET, dynamo=False, do_constant_folding=True,
        )
    m = onnx.load(path)
    # pin the static output dims ([N, 4], [N, 4, 6], [N, 4, 2]); the exporter names Reshape dims symbolically
    static = {output_names[0]: [4], output_names[1]: [4, 6], output_names[2]: [4, 2]}
    for o in m.graph.output:
        dims = o.type.tensor_type.shape.dim
        dims[0].dim_param = "N"
        for d, val in zip(dims[1:], static[o.name]):
            d.ClearField("dim_param")
            d.dim_value = val
    meta = {
        "prop3d.contract": CONTRACT,
        "prop3d.channels": channels,
        "prop3d.classes": ",".join(CLASSES),
        "prop3d.train_scale": str(train_scale),
        "prop3d.version": version,
    }
    meta.update(extra_meta or {})
    del m.metadata_props[:]
    for k, v in meta.items():
        e = m.metadata_props.add()
        e.key = k
        e.value = v
    m.producer_name = "prop3d services/scoring/train"
    onnx.checker.check_model(m)
    onnx.save(m, path)
    return path


def check_against_torch(net, channels, path, args=None, threads=2):
    """Max abs difference between torch and onnxruntime outputs on `args` (default: dummy inputs)."""
    import numpy as np
    import onnxruntime as ort

    if args is None:
        args = dummy_inputs(channels, h=128, w=400, n=17, seed=1)
    wrapper = ExportWrapper(net.eval()).eval()
    with torch.no_grad():
        ref = [t.numpy() for t in wrapper(*args)]
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    feed = {n: a.numpy().astype(np.float32) for n, a in zip(names, args)}
    out = sess.run(None, feed)
    return [float(np.abs(a - b).max()) for a, b in zip(ref, out)]
