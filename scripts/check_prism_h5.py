"""Checks a generated PRISM set with h5py (CI only; never needed at run time).

Every `<scene_id>.hdf5` in the tar shards must hold the datasets, dtypes, shapes, compression
and attributes of docs/design/graspmolmo-pipeline.md section 3.7, and every CSV row must name an
existing obs whose annotation's grasp_description equals matching_grasp_desc.

Usage: python check_prism_h5.py <root>
"""
import csv
import glob
import io
import os
import sys
import tarfile

import h5py
import numpy as np


def fail(msg):
    print("FAIL:", msg)
    sys.exit(1)


def annot_field(text, key):
    for line in text.splitlines():
        if line.startswith(key + ": "):
            v = line[len(key) + 2:]
            if v.startswith("'") and v.endswith("'"):
                v = v[1:-1].replace("''", "'")
            return v
    fail(f"annot has no {key}: {text!r}")


def check_scene(name, f):
    views = sorted(k for k in f.keys() if k.startswith("view_"))
    if not views:
        fail(f"{name}: no views")
    descs = {}
    for v in views:
        g = f[v]
        rgb = g["rgb"]
        h, w = rgb.shape[:2]
        want = {
            "rgb": ((h, w, 3), np.uint8),
            "xyz": ((h, w, 3), np.float32),
            "seg": ((h, w), np.uint32),
            "view_pose": ((4, 4), np.float64),
            "cam_params": ((3, 3), np.float64),
        }
        for k, (shape, dtype) in want.items():
            d = g[k]
            if d.shape != shape or d.dtype != dtype:
                fail(f"{name}/{v}/{k}: {d.shape} {d.dtype}, expected {shape} {dtype}")
            if d.compression != "gzip":
                fail(f"{name}/{v}/{k}: compression {d.compression}")
        attrs = {k: (a.decode() if isinstance(a, bytes) else str(a)) for k, a in rgb.attrs.items()}
        for k, val in [("CLASS", "IMAGE"), ("IMAGE_VERSION", "1.2"),
                       ("IMAGE_SUBCLASS", "IMAGE_TRUECOLOR"), ("INTERLACE_MODE", "INTERLACE_PIXEL")]:
            if attrs.get(k) != val:
                fail(f"{name}/{v}/rgb attribute {k} = {attrs.get(k)!r}")
        names = [n.decode() if isinstance(n, bytes) else n for n in g["object_names"][()]]
        if h5py.check_string_dtype(g["object_names"].dtype) is None:
            fail(f"{name}/{v}/object_names is not a string dataset")
        seg = g["seg"][()]
        if seg.max() > len(names):
            fail(f"{name}/{v}: seg id {seg.max()} beyond {len(names)} names")
        for s in range(1, len(names) + 1):
            if not (seg == s).any():
                fail(f"{name}/{v}: object {names[s - 1]} has no pixel")
        xyz = g["xyz"][()]
        K = g["cam_params"][()]
        if not (K[0, 1] == 0 and K[2, 2] == 1 and K[0, 2] == w / 2 and K[1, 2] == h / 2):
            fail(f"{name}/{v}: K {K}")
        pose = g["view_pose"][()]
        if abs(np.linalg.det(pose[:3, :3]) - 1) > 1e-9:
            fail(f"{name}/{v}: view_pose is not a rotation")
        obs = sorted((k for k in g.keys() if k.startswith("obs_")), key=lambda k: int(k[4:]))
        if len(obs) < 2:
            fail(f"{name}/{v}: {len(obs)} obs")
        for o in obs:
            og = g[o]
            for k, shape in [("grasp_pose", (4, 4)), ("grasp_point", (3,)), ("grasp_point_px", (2,))]:
                d = og[k]
                if d.shape != shape or d.dtype != np.float64 or d.compression != "gzip":
                    fail(f"{name}/{v}/{o}/{k}: {d.shape} {d.dtype} {d.compression}")
            a = og["annot"]
            if a.shape != () or h5py.check_string_dtype(a.dtype) is None:
                fail(f"{name}/{v}/{o}/annot: shape {a.shape} dtype {a.dtype}")
            text = a[()]
            text = text.decode() if isinstance(text, bytes) else text
            descs[(v, o)] = annot_field(text, "grasp_description")
            p = og["grasp_point"][()]
            px = og["grasp_point_px"][()]
            proj = K @ p
            if np.abs(proj[:2] / proj[2] - px).max() > 1e-9:
                fail(f"{name}/{v}/{o}: grasp_point_px is not the projection of grasp_point")
        if xyz[..., 2].min() < 0:
            fail(f"{name}/{v}: negative depth")
    return descs


def main(root):
    scenes = {}
    for split in ["train", "test"]:
        for t in sorted(glob.glob(os.path.join(root, f"PRISM-{split}", "*.tar"))):
            with tarfile.open(t) as tf:
                for m in tf.getmembers():
                    data = tf.extractfile(m).read()
                    with h5py.File(io.BytesIO(data), "r") as f:
                        scenes[m.name] = check_scene(m.name, f)
    if not scenes:
        fail("no scenes in the tar shards")
    rows = 0
    for split in ["train", "test"]:
        with open(os.path.join(root, f"{split}.csv"), newline="") as fh:
            r = csv.DictReader(fh)
            want = ["scene_path", "scene_id", "view_id", "obs_id", "task",
                    "original_grasp_desc", "matching_grasp_desc"]
            if r.fieldnames != want:
                fail(f"{split}.csv columns {r.fieldnames}")
            for row in r:
                d = scenes.get(row["scene_path"], {}).get((row["view_id"], row["obs_id"]))
                if d != row["matching_grasp_desc"]:
                    fail(f"{split}.csv row {row}: obs description {d!r}")
                rows += 1
    print(f"h5py {h5py.__version__}: {len(scenes)} scenes and {rows} rows checked")


if __name__ == "__main__":
    main(sys.argv[1])
