#!/usr/bin/env python3
"""Does a model trained on "point to the object" (docs/training.md, issue #32) read rendered
one-object scenes? For the first view of each of N scenes of a PRISM folder that `graspmolmo
datagen --objects 1-1` wrote, it asks `graspmolmo generate --model CKPT` "point to the object"
and counts answers naming the scene's category and points within 4 px of the object's pixels
(its `seg` mask), beside the chance of a uniform point landing there.

    python3 scripts/probe_objects.py CKPT N DATA [--bin target/release/graspmolmo] [--named]

With `--named` (views of several objects, `datagen --objects 2-3`; the `target = "named"`
source) it asks "point to the mug" for every object of the first view of each of N scenes and
counts points within 4 px of the named object, beside a uniform point's chance of that, and
answers whose nearest object is the named one, beside one of the view's objects drawn at random.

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
    ap.add_argument("--named", action="store_true")
    a = ap.parse_args()
    if a.named:
        return probe_named(a)
    n, hit, chance, named = 0, 0, 0.0, 0
    png = tempfile.NamedTemporaryFile(suffix=".png", delete=False).name
    for v, seg in first_views(a.data):
        objects = objects_of(v)
        if not objects:
            continue
        first, category = objects[0]
        near = near_mask(seg == first)
        Image.fromarray(v["rgb"][()]).save(png)
        out = ask(a, png, "point to the object")
        n += 1
        chance += near.mean()
        named += category in out.lower()
        hit += lands_in(out, near)
        if n >= a.n:
            break
    print(f"{a.checkpoint}: {n} scenes; the category named {named / n:.0%} (chance 1/8); "
          f"the point within 4 px of the object {hit / n:.0%} (a uniform point {chance / n:.1%})")


def first_views(data):
    """The first view of each scene of a PRISM folder, with its seg mask (`test.csv` when the
    folder's name contains "heldout", `train.csv` otherwise)."""
    split = "test.csv" if "heldout" in data else "train.csv"
    seen = set()
    for r in csv.DictReader(open(f"{data}/{split}")):
        if r["scene_path"] in seen:
            continue
        seen.add(r["scene_path"])
        v = h5py.File(f"{data}/obs/{r['scene_path']}", "r")[r["view_id"]]
        yield v, v["seg"][()]


def objects_of(view):
    """(seg id, lower-case category) of each object of a view, the support and frame left out."""
    names = [x.decode() if isinstance(x, bytes) else x for x in view["object_names"][()]]
    return [(i + 1, nm.split("_")[0].lower()) for i, nm in enumerate(names)
            if not nm.startswith(NOT_OBJECTS)]


def near_mask(mask):
    near = np.zeros_like(mask)
    for dy in range(-4, 5):
        for dx in range(-4, 5):
            near |= np.roll(np.roll(mask, dy, 0), dx, 1)
    return near


def answer_pixel(answer, shape):
    """The answer's first point (Molmo's 0-100 coordinates) in pixels of an image of `shape`
    (rows, columns), or None without one."""
    m = re.search(r'x="([\d.]+)" y="([\d.]+)"', answer)
    if not m:
        return None
    h, w = shape
    return float(m.group(1)) / 100 * w, float(m.group(2)) / 100 * h


def lands_in(answer, near):
    """Whether the answer's first point lies in the mask `near`."""
    p = answer_pixel(answer, near.shape)
    if p is None:
        return False
    h, w = near.shape
    return bool(near[min(int(p[1]), h - 1), min(int(p[0]), w - 1)])


def nearest_object(answer, seg, objects):
    """The seg id of the object whose pixels lie nearest the answer's first point (None without one)."""
    p = answer_pixel(answer, seg.shape)
    if p is None:
        return None
    x, y = p
    best = None
    for i, _ in objects:
        ys, xs = np.nonzero(seg == i)
        d = np.min((xs - x) ** 2 + (ys - y) ** 2)
        if best is None or d < best[0]:
            best = (d, i)
    return best[1]


def ask(a, png, prompt):
    return subprocess.run(
        [a.bin, "generate", "--model", a.checkpoint, "--image", png,
         "--prompt", prompt, "--max-new-tokens", "30"],
        capture_output=True, text=True, check=True,
    ).stdout


def probe_named(a):
    scenes, n, hit, chance, picked, pick_chance = 0, 0, 0, 0.0, 0, 0.0
    png = tempfile.NamedTemporaryFile(suffix=".png", delete=False).name
    for v, seg in first_views(a.data):
        objects = [(i, c) for i, c in objects_of(v) if (seg == i).any()]
        if len(objects) < 2 or len({c for _, c in objects}) < len(objects):
            continue
        Image.fromarray(v["rgb"][()]).save(png)
        for i, category in objects:
            near = near_mask(seg == i)
            out = ask(a, png, f"point to the {category}")
            n += 1
            chance += near.mean()
            hit += lands_in(out, near)
            picked += nearest_object(out, seg, objects) == i
            pick_chance += 1 / len(objects)
        scenes += 1
        if scenes >= a.n:
            break
    print(f"{a.checkpoint}: {scenes} scenes, {n} objects named; the point within 4 px of the "
          f"named object {hit / n:.0%} (a uniform point {chance / n:.1%}); the object nearest "
          f"the point the named one {picked / n:.0%} (one of the view's objects at random "
          f"{pick_chance / n:.0%})")


if __name__ == "__main__":
    main()
