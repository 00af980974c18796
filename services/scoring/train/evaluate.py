"""RoI-level validation of an exported scoring model on the val frames (onnxruntime, the shipped file).

    python evaluate.py MODEL.onnx [--scales 1.0 1.5] [--split val]

Every cached 3DOP proposal of every val frame (stereo proposals where the frame has image_3, lidar
otherwise) is labelled as in training (fg: 2D IoU >= 0.5 with a ground-truth box, bg: best IoU < 0.3, the rest
ignored) and scored. Reports: RoI classification accuracy (all labelled RoIs, and the class-balanced mean of
the per-class accuracies), per-class foreground recall at score 0.5, mean |delta error| of the foreground RoIs'
own-class box deltas (and of zero deltas, i.e. the proposals as they are), median orientation error (deg).
"""
import argparse
import json

import numpy as np
import onnxruntime as ort

from dataset import Frame, available_ids, make_inputs
from model import CLASSES


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--scales", type=float, nargs="+", default=[1.5])
    ap.add_argument("--split", default="val")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    sess = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    hha = "disparity" in names
    frames = [Frame(i, need_depth=hha) for i in available_ids(a.split)]
    counts = {CLASSES[c]: int(sum((f.gt["cls"] == c).sum() for f in frames)) for c in (1, 2, 3)}
    results = {"frames": len(frames), "stereo_frames": int(sum(f.stereo for f in frames)), "objects": counts}
    for s in a.scales:
        L, P, D, T, O, OT = [], [], [], [], [], []
        for f in frames:
            keep = f.p_labels >= 0
            x = make_inputs(f, s, False, f.props["box2d"][keep])
            feed = {"image": x["image"].numpy(), "rois": x["rois"].numpy(), "context_rois": x["context_rois"].numpy()}
            if hha:
                feed.update(disparity=x["disparity"].numpy(), camera=x["camera"].numpy(), plane=x["plane"].numpy())
            prob, box, ori = sess.run(None, feed)
            lab = f.p_labels[keep]
            L.append(lab)
            P.append(prob)
            fg = lab > 0
            D.append(box[fg, lab[fg]])
            T.append(f.p_deltas[keep][fg])
            O.append(ori[fg, lab[fg]])
            OT.append(f.p_ori[keep][fg])
        lab, prob = np.concatenate(L), np.concatenate(P)
        d, t, o, ot = np.concatenate(D), np.concatenate(T), np.concatenate(O), np.concatenate(OT)
        pred = prob.argmax(1)
        r = {"rois": int(len(lab)), "fg_rois": {CLASSES[c]: int((lab == c).sum()) for c in (1, 2, 3)},
             "accuracy": float((pred == lab).mean())}
        per = [float((pred[lab == c] == c).mean()) for c in range(4) if (lab == c).any()]
        r["balanced_accuracy"] = float(np.mean(per))
        r["bg_accuracy"] = float((pred[lab == 0] == 0).mean())
        r["fg_recall_at_0.5"] = {CLASSES[c]: (float((prob[lab == c, c] >= 0.5).mean()) if (lab == c).any() else None)
                                 for c in (1, 2, 3)}
        r["bg_false_pos_at_0.5"] = float((prob[lab == 0, 1:].max(1) >= 0.5).mean())
        names6 = ["tx", "ty", "tz", "th", "tw", "tl"]
        r["mean_abs_delta_error"] = {n: float(v) for n, v in zip(names6, np.abs(d - t).mean(0))}
        r["mean_abs_delta_error_all"] = float(np.abs(d - t).mean())
        r["mean_abs_delta_zero"] = {n: float(v) for n, v in zip(names6, np.abs(t).mean(0))}
        r["mean_abs_delta_zero_all"] = float(np.abs(t).mean())
        err = np.abs((np.arctan2(o[:, 1], o[:, 0]) - np.arctan2(ot[:, 1], ot[:, 0]) + np.pi) % (2 * np.pi) - np.pi)
        r["median_orientation_error_deg"] = float(np.degrees(np.median(err))) if len(err) else None
        results[f"scale_{s}"] = r
    print(json.dumps(results, indent=1))
    if a.json:
        json.dump(results, open(a.json, "w"), indent=1)


if __name__ == "__main__":
    main()
