#!/usr/bin/env python3
# Usage: target/onnxruntime-venv/bin/python benches/experiments/conv_space_to_depth.py SRC_BUNDLE DST_BUNDLE
# Experiment for docs/benchmarks.md: in a copy of an fp32 bundle, every 4x4 stride-2 pad-1 Conv
# of the frame graph becomes Pad(1) -> SpaceToDepth(2) -> 2x2 stride-1 Conv with re-arranged
# weights W'[o, (dy*2+dx)*C + c, a, b] = W[o, c, 2a+dy, 2b+dx] (exactly the same sums).
# Checks parity against the original on ONNX Runtime; manifest SHA-256 updated.
import hashlib, json, shutil, sys, onnx, numpy as np
from onnx import helper as h, numpy_helper as nh
import onnxruntime as ort
src, dst = sys.argv[1], sys.argv[2]
shutil.rmtree(dst, ignore_errors=True); shutil.copytree(src, dst)
man = json.load(open(f"{dst}/manifest.json"))
g = next(g for g in man["graphs"] if g["role"].lower() == "frame")
path = f"{dst}/{g['file']}"
m = onnx.load(path)
init = {t.name: t for t in m.graph.initializer}
nodes = []
for n in m.graph.node:
    attrs = {a.name: h.get_attribute_value(a) for a in n.attribute}
    if n.op_type == "Conv" and attrs.get("kernel_shape") == [4, 4] and attrs.get("strides") == [2, 2] and attrs.get("pads") == [1, 1, 1, 1]:
        W = nh.to_array(init[n.input[1]])
        O, C = W.shape[:2]
        W2 = np.zeros((O, 4 * C, 2, 2), np.float32)
        for dy in range(2):
            for dx in range(2):
                for a in range(2):
                    for b in range(2):
                        W2[:, (dy * 2 + dx) * C:(dy * 2 + dx + 1) * C, a, b] = W[:, :, 2 * a + dy, 2 * b + dx]
        p = n.name
        m.graph.initializer.extend([nh.from_array(W2, p + ".w_s2d"), nh.from_array(np.array([0, 0, 1, 1, 0, 0, 1, 1], np.int64), p + ".pads")])
        nodes += [h.make_node("Pad", [n.input[0], p + ".pads"], [p + "_padded"], mode="constant"),
                  h.make_node("SpaceToDepth", [p + "_padded"], [p + "_s2d"], blocksize=2),
                  h.make_node("Conv", [p + "_s2d", p + ".w_s2d", n.input[2]], list(n.output), kernel_shape=[2, 2], strides=[1, 1])]
    else:
        nodes.append(n)
del m.graph.node[:]; m.graph.node.extend(nodes)
onnx.save(m, path)
g["sha256"] = hashlib.sha256(open(path, "rb").read()).hexdigest()
json.dump(man, open(f"{dst}/manifest.json", "w"), indent=2)
rng = np.random.default_rng(0)
a = ort.InferenceSession(f"{src}/{g['file']}"); b = ort.InferenceSession(path)
worst = 0.0
for _ in range(20):
    feed = {i.name: rng.integers(0, 256, i.shape, dtype=np.uint8) for i in a.get_inputs()}
    for x, y in zip(a.run(None, feed), b.run(None, feed)):
        worst = max(worst, float(np.abs(x - y).max()))
print(f"{g['file']}: max |orig - rewritten| on ORT = {worst:.2e}")
