#!/usr/bin/env python3
"""Does a model trained on "point to the object" (docs/training.md, issue #32) read rendered
one-object scenes? For the first view of each of N scenes of a PRISM folder that `graspmolmo
datagen --objects 1-1` wrote, it asks `graspmolmo generate --model CKPT` "point to the object"
and counts answers naming the scene's category and points within 4 px of the object's pixels
(its `seg` mask), beside the chance of a uniform point landing there.

    python3 scripts/probe_objects.py CKPT N DATA [--bin target/release/graspmolmo]

Needs numpy, h5py and Pillow (a virtual environment: `pip install numpy h5py pillow`). DATA's
`test.csv` is read when the folder's name contains "heldout", its `train.csv` otherwise.
"""
import argparse
import csv
import re
import subprocess
import tempfile

import h5py
import numpy as np
from PIL import Image

NOT_OBJECTS = ("support", "floor", "x_", "y_")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("n", type=int)
    ap.add_argument("data")
    ap.add_argument("--bin", default="target/release/graspmolmo")
    a = ap.parse_args()
    split = "test.csv" if "heldout" in a.data else "train.csv"
    rows = list(csv.DictReader(open(f"{a.data}/{split}")))
    seen, n, hit, chance, named = set(), 0, 0, 0.0, 0
    png = tempfile.NamedTemporaryFile(suffix=".png", delete=False).name
    for r in rows:
        if r["scene_path"] in seen:
            continue
        seen.add(r["scene_path"])
        v = h5py.File(f"{a.data}/obs/{r['scene_path']}", "r")[r["view_id"]]
        seg = v["seg"][()]
        names = [x.decode() if isinstance(x, bytes) else x for x in v["object_names"][()]]
        ids = [i + 1 for i, nm in enumerate(names) if not nm.startswith(NOT_OBJECTS)]
        if not ids:
            continue
        mask = seg == ids[0]
        near = np.zeros_like(mask)
        for dy in range(-4, 5):
            for dx in range(-4, 5):
                near |= np.roll(np.roll(mask, dy, 0), dx, 1)
        category = names[ids[0] - 1].split("_")[0].lower()
        Image.fromarray(v["rgb"][()]).save(png)
        out = subprocess.run(
            [a.bin, "generate", "--model", a.checkpoint, "--image", png,
             "--prompt", "point to the object", "--max-new-tokens", "30"],
            capture_output=True, text=True, check=True,
        ).stdout
        n += 1
        chance += near.mean()
        named += category in out.lower()
        m = re.search(r'x="([\d.]+)" y="([\d.]+)"', out)
        if m:
            h, w = seg.shape
            x = min(int(float(m.group(1)) / 100 * w), w - 1)
            y = min(int(float(m.group(2)) / 100 * h), h - 1)
            hit += bool(near[y, x])
        if n >= a.n:
            break
    print(f"{a.checkpoint}: {n} scenes; the category named {named / n:.0%} (chance 1/8); "
          f"the point within 4 px of the object {hit / n:.0%} (a uniform point {chance / n:.1%})")


if __name__ == "__main__":
    main()
