"""Read a dynamind-sim demonstration data set with numpy + safetensors only.

    python3 sim/python/read_dataset.py data/

Prints each episode's instruction, shapes and success; `load(dir, i)` returns one episode as a
dict of numpy arrays plus its index entry (see sim/README.md for the format).
"""
import json
import os
import sys

from safetensors import safe_open
from safetensors.numpy import load_file


def index(directory):
    with open(os.path.join(directory, "index.json")) as f:
        idx = json.load(f)
    if idx["format"] != 1:
        raise ValueError(f"{directory}/index.json: format {idx['format']} is not 1")
    return idx


def load(directory, i):
    entry = index(directory)["episodes"][i]
    path = os.path.join(directory, entry["file"])
    tensors = load_file(path)  # frames u8 [T,3,H,W], actions f32 [T,A], ...
    with safe_open(path, "np") as f:
        meta = f.metadata()  # the index entry again, values as strings
    assert meta["task"] == entry["task"]
    return entry, tensors


if __name__ == "__main__":
    d = sys.argv[1]
    for i, e in enumerate(index(d)["episodes"]):
        _, t = load(d, i)
        shapes = {k: tuple(v.shape) for k, v in sorted(t.items())}
        print(f"{e['file']}: {e['instruction']!r} success={e['success']} {shapes}")
