#!/usr/bin/env python3
"""What a data set's labels say, per family and for solved / failed episodes: how many episodes
ended in success, how many ticks they hold, how often the label's gripper differs from what was
sent, and how often the label is a *hold* (its joints equal the command sent the tick before: the
expert stays put). For a plain demonstration set the labels are the actions themselves; for a
relabelled DAgger set (`dynamind-train dagger --relabel`) they are the `expert_actions`.

    scripts/relabel_stats.py data/relabel-demo-s11

Reads the episode files' safetensors headers directly (standard library only).
"""
import collections
import json
import os
import struct
import sys


def tensors(path):
    """The episode file's metadata and its f32 tensors by name."""
    raw = open(path, "rb").read()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + n])
    out = {}
    for name, t in header.items():
        if name != "__metadata__" and t["dtype"] == "F32":
            a, b = t["data_offsets"]
            out[name] = struct.unpack("<%df" % ((b - a) // 4), raw[8 + n + a : 8 + n + b])
    return header["__metadata__"], out


def main(d):
    files = sorted(f for f in os.listdir(d) if f.endswith(".safetensors"))
    c = collections.defaultdict(collections.Counter)
    for f in files:
        meta, t = tensors(os.path.join(d, f))
        sent = t["actions"]
        label = t.get("expert_actions", sent)
        a = len(sent) // int(meta["steps"])
        j = a - 1
        k = c[(meta["family"], meta["success"] == "true")]
        k["episodes"] += 1
        for i in range(int(meta["steps"])):
            close_sent, close_label = sent[i * a + j] >= 0.5, label[i * a + j] >= 0.5
            k["ticks"] += 1
            k["sent closed, labelled open"] += close_sent and not close_label
            k["sent open, labelled closed"] += close_label and not close_sent
            if i > 0:
                k["ticks after the first"] += 1
                k["hold"] += all(label[i * a + q] == sent[(i - 1) * a + q] for q in range(j))
    print("| family | solved | episodes | ticks | hold labels | sent closed, labelled open | sent open, labelled closed |")
    print("|---|---|---|---|---|---|---|")
    for (fam, ok), k in sorted(c.items()):
        print(
            f"| {fam} | {'yes' if ok else 'no'} | {k['episodes']} | {k['ticks']} | "
            f"{100 * k['hold'] / max(1, k['ticks after the first']):.0f} % | "
            f"{k['sent closed, labelled open']} | {k['sent open, labelled closed']} |"
        )


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: scripts/relabel_stats.py DATA_DIR")
    main(sys.argv[1])
