# Cross-check a bundle with ONNX Runtime (a second ONNX implementation) against a run's golden
# (episode 0): `target/onnxruntime-venv/bin/python exporter/scripts/ort_check.py RUN_DIR BUNDLE_DIR`
# (the venv comes from scripts/install-onnxruntime.sh). Needs only numpy + onnxruntime.
import sys, json, numpy as np, onnxruntime as ort, struct
def load_st(p):
    b=open(p,'rb').read(); n=struct.unpack('<Q',b[:8])[0]; h=json.loads(b[8:8+n]); base=8+n; out={}
    for k,v in h.items():
        if k=='__metadata__': continue
        dt={'F32':np.float32,'U8':np.uint8}[v['dtype']]; s,e=v['data_offsets']
        out[k]=np.frombuffer(b[base+s:base+e],dtype=dt).reshape(v['shape'])
    return out
run, bundle = sys.argv[1], sys.argv[2]
g=load_st(run+'/golden.safetensors'); m=json.load(open(bundle+'/manifest.json'))
for gr in m['graphs']:
    so=ort.SessionOptions(); so.intra_op_num_threads=1
    s=ort.InferenceSession(bundle+'/'+gr['file'], so)
    role=gr['role']; worst=0
    n=g[f"ep0.{role}.{gr['inputs'][0]['name']}"].shape[0]
    for t in range(n):
        feed={i['name']: g[f"ep0.{role}.{i['name']}"][t:t+1].reshape(i['shape']) for i in gr['inputs']}
        outs=s.run(None, feed)
        for o,info in zip(outs, gr['outputs']):
            worst=max(worst, float(np.abs(o.reshape(-1)-g[f"ep0.{role}.{info['name']}"][t].reshape(-1)).max()))
    print(bundle.split('/')[-1], role, 'ORT max abs err vs golden', f'{worst:.2e}', 'cases', n)
