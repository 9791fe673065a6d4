#!/usr/bin/env python3
# Usage: target/onnxruntime-venv/bin/python benches/experiments/fold_layernorm_affine.py SRC_BUNDLE DST_BUNDLE
# Experiment for docs/benchmarks.md: in a copy of an fp32 bundle, every LayerNormalization whose
# output feeds only MatMul(W) [+ Add(b)] gets gamma = 1 and no beta; the constants move into
# the linears (W' = diag(gamma)·W, b' = b + beta·W). Exact up to float rounding. Then checks
# parity against the original graph on ONNX Runtime. Manifest SHA-256 updated.
import hashlib, json, shutil, sys, onnx, numpy as np
from onnx import numpy_helper as nh
import onnxruntime as ort
src, dst = sys.argv[1], sys.argv[2]
shutil.rmtree(dst, ignore_errors=True); shutil.copytree(src, dst)
man = json.load(open(f"{dst}/manifest.json"))
for g in man["graphs"]:
    path = f"{dst}/{g['file']}"
    m = onnx.load(path)
    init = {t.name: t for t in m.graph.initializer}
    cons = {}
    for n in m.graph.node:
        for i in n.input: cons.setdefault(i, []).append(n)
    folded = 0
    for n in m.graph.node:
        if n.op_type != "LayerNormalization" or len(n.input) < 2: continue
        users = cons.get(n.output[0], [])
        if not users or any(u.op_type != "MatMul" or u.input[1] not in init for u in users): continue
        gamma = nh.to_array(init[n.input[1]]).astype(np.float32)
        beta = nh.to_array(init[n.input[2]]).astype(np.float32) if len(n.input) > 2 and n.input[2] else np.zeros_like(gamma)
        ok = True
        for u in users:
            adds = cons.get(u.output[0], [])
            if len(adds) != 1 or adds[0].op_type != "Add" or not any(i in init for i in adds[0].input): ok = False
        if not ok: continue
        for u in users:
            W = nh.to_array(init[u.input[1]]).astype(np.float32)
            add = cons[u.output[0]][0]
            bname = [i for i in add.input if i in init][0]
            b = nh.to_array(init[bname]).astype(np.float32)
            wn, bn = u.input[1] + ".lnfold", bname + ".lnfold"
            m.graph.initializer.extend([nh.from_array((gamma[:, None] * W).astype(np.float32), wn),
                                        nh.from_array((b + beta @ W).astype(np.float32), bn)])
            u.input[1] = wn
            add.input[list(add.input).index(bname)] = bn
        ones = n.name + ".ones"
        m.graph.initializer.append(nh.from_array(np.ones_like(gamma), ones))
        n.input[1] = ones
        if len(n.input) > 2: del n.input[2]
        folded += 1
    if folded:
        onnx.save(m, path)
        g["sha256"] = hashlib.sha256(open(path, "rb").read()).hexdigest()
    print(f"{g['file']}: folded {folded} LayerNorm affines")
json.dump(man, open(f"{dst}/manifest.json", "w"), indent=2)
rng = np.random.default_rng(0)
for g in man["graphs"]:
    a = ort.InferenceSession(f"{src}/{g['file']}"); b = ort.InferenceSession(f"{dst}/{g['file']}")
    worst = 0.0
    for _ in range(20):
        feed = {}
        for i in a.get_inputs():
            if i.type == "tensor(uint8)": feed[i.name] = rng.integers(0, 256, i.shape, dtype=np.uint8)
            elif "mask" in i.name: feed[i.name] = (rng.random(i.shape) < 0.7).astype(np.float32)
            else: feed[i.name] = rng.standard_normal(i.shape).astype(np.float32)
        for x, y in zip(a.run(None, feed), b.run(None, feed)):
            worst = max(worst, float(np.abs(x - y).max()))
    print(f"{g['file']}: max |orig - rewritten| on ORT = {worst:.2e}")
