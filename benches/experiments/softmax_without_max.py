#!/usr/bin/env python3
# Usage: target/onnxruntime-venv/bin/python benches/experiments/softmax_without_max.py SRC_BUNDLE DST_BUNDLE
# (needs `pip install onnx` in that venv; scripts/install-onnxruntime.sh makes it).
# Experiment for docs/benchmarks.md: a copy of a bundle whose Softmax nodes become
# Exp(Min(s, 80)) / ReduceSum(Exp(...)) (no max subtraction; scores are clamped so exp cannot
# overflow, the causal -1e9 entries still give exp = 0). Manifest SHA-256 updated.
import hashlib, json, shutil, sys, onnx, numpy as np
from onnx import helper as h, numpy_helper as nh
src, dst = sys.argv[1], sys.argv[2]
shutil.rmtree(dst, ignore_errors=True); shutil.copytree(src, dst)
man = json.load(open(f"{dst}/manifest.json"))
for g in man["graphs"]:
    path = f"{dst}/{g['file']}"
    m = onnx.load(path)
    nodes = []
    changed = False
    for n in m.graph.node:
        if n.op_type == "Softmax":
            s, y = n.input[0], n.output[0]
            p = n.name or y
            nodes += [h.make_node("Min", [s, p+"_cap"], [p+"_c"]), h.make_node("Exp", [p+"_c"], [p+"_e"]),
                      h.make_node("ReduceSum", [p+"_e", p+"_ax"], [p+"_s"], keepdims=1), h.make_node("Div", [p+"_e", p+"_s"], [y])]
            m.graph.initializer.extend([nh.from_array(np.array(80.0, np.float32), p+"_cap"), nh.from_array(np.array([-1], np.int64), p+"_ax")])
            changed = True
        else:
            nodes.append(n)
    if changed:
        del m.graph.node[:]; m.graph.node.extend(nodes)
        onnx.save(m, path)
        g["sha256"] = hashlib.sha256(open(path, "rb").read()).hexdigest()
json.dump(man, open(f"{dst}/manifest.json", "w"), indent=2)
# Parity on ONNX Runtime: original vs rewritten graph on random inputs.
import onnxruntime as ort
rng = np.random.default_rng(0)
for g in man["graphs"]:
    a = ort.InferenceSession(f"{src}/{g['file']}"); b = ort.InferenceSession(f"{dst}/{g['file']}")
    worst = 0.0
    for _ in range(20):
        feed = {}
        for i in a.get_inputs():
            shp = i.shape
            if i.type == "tensor(uint8)": feed[i.name] = rng.integers(0, 256, shp, dtype=np.uint8)
            elif "mask" in i.name: feed[i.name] = (rng.random(shp) < 0.7).astype(np.float32)
            else: feed[i.name] = rng.standard_normal(shp).astype(np.float32)
        for x, y in zip(a.run(None, feed), b.run(None, feed)):
            worst = max(worst, float(np.abs(x - y).max()))
    print(f"{g['file']}: max |orig - rewritten| on ORT = {worst:.2e}")
