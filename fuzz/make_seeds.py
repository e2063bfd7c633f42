#!/usr/bin/env python3
"""Writes the fuzz targets' seed corpora (docs/fuzzing.md): small valid inputs of every format,
made here with the standard library (PNG, .npy, safetensors, GGUF, tar, JSON, TOML, YAML) or
taken from the project's files (the sample scene, the tiny model's config, the training configs,
the PRISM fixture's HDF5 scenes), and parquet through pyarrow when it can be imported.

    python3 fuzz/make_seeds.py OUT     # OUT/<target>/<name>, one folder per target

A target whose first input byte selects a parser gets that byte in front of each seed.
"""

import base64
import io
import json
import os
import struct
import sys
import tarfile
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIX = Path(os.environ.get("GRASPMOLMO_FIXTURES") or ROOT / "tests" / "fixtures")


def png(width, height, channels, depth, pixel):
    """A PNG of `channels` (1 = grey, 3 = RGB) at `depth` bits, pixel(x, y) -> tuple."""
    colour = {1: 0, 3: 2}[channels]
    raw = bytearray()
    for y in range(height):
        raw.append(0)
        for x in range(width):
            for v in pixel(x, y):
                raw += v.to_bytes(depth // 8, "big")

    def chunk(kind, data):
        c = kind + data
        return struct.pack(">I", len(data)) + c + struct.pack(">I", zlib.crc32(c) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(bytes(raw)))
            + chunk(b"IEND", b""))


def npy(descr, shape, values, fmt):
    header = "{'descr': '%s', 'fortran_order': False, 'shape': (%s), }" % (
        descr, "".join(f"{d}, " for d in shape) if len(shape) != 1 else f"{shape[0]},")
    pad = 64 - (10 + len(header) + 1) % 64
    header = header + " " * pad + "\n"
    return (b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode()
            + b"".join(struct.pack(fmt, v) for v in values))


def safetensors(tensors):
    """tensors: [(name, dtype, shape, bytes)]"""
    header, data = {}, b""
    for name, dtype, shape, raw in tensors:
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [len(data), len(data) + len(raw)]}
        data += raw
    header["__metadata__"] = {"format": "pt"}
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + data


def gguf():
    """GGUF v3: two metadata keys, an f32 tensor and a q8_0 tensor (one 32-value block)."""
    def string(s):
        b = s.encode()
        return struct.pack("<Q", len(b)) + b

    meta = [("general.architecture", 8, string("molmo")),
            ("graspmolmo.quantization", 8, string("q8"))]
    tensors = [("model.a.weight", [3, 2], 0, 24), ("model.q.weight", [32, 1], 8, 34)]
    out = b"GGUF" + struct.pack("<IQQ", 3, len(tensors), len(meta))
    for k, t, v in meta:
        out += string(k) + struct.pack("<I", t) + v
    offset = 0
    for name, dims, ggml_type, size in tensors:
        out += string(name) + struct.pack("<I", len(dims)) + b"".join(struct.pack("<Q", d) for d in dims)
        out += struct.pack("<IQ", ggml_type, offset)
        offset += (size + 31) // 32 * 32
    out += b"\0" * (-len(out) % 32)
    out += struct.pack("<6f", 1, 2, 3, 4, 5, 6) + b"\0" * 8
    out += struct.pack("<e", 0.5) + bytes(range(32))
    return out


def tar(members):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as t:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def main(out):
    seeds = {}

    def add(target, name, data, selector=None):
        if isinstance(data, str):
            data = data.encode()
        if selector is not None:
            data = bytes([selector]) + data
        seeds.setdefault(target, {})[name] = data

    # answer
    for i, s in enumerate([
        'on the handle, fingers pinching its sides <point x="61.5" y="40.2" alt="grasp">grasp</point>',
        '<points x1="10.0" y1="20.0" x2="30.5" y2="40.5" alt="mugs">mugs</points>',
        "the rim of the bowl (45.0, 12.5)",
        "I cannot see it.",
        'grasp: the spout <point x="100.0" y="0.0" alt="x">x</point>',
    ]):
        add("answer", f"answer-{i}", s)

    # npy
    eye = [1.0 if i % 5 == 0 else 0.0 for i in range(16)]
    add("npy", "grasps-f4", npy("<f4", [2, 4, 4], eye * 2, "<f"))
    add("npy", "grasps-f8", npy("<f8", [1, 4, 4], eye, "<d"))
    add("npy", "depth-u2", npy("<u2", [2, 3], [1000, 0, 1200, 900, 65535, 1], "<H"))
    add("npy", "bool", npy("|b1", [3], [1, 0, 1], "<B"))
    add("npy", "scalar", npy("<i8", [], [7], "<q"))

    # image: 0 colour, 1 depth, 2 depth with 8-bit accepted
    add("image", "rgb", png(4, 3, 3, 8, lambda x, y: (x * 60, y * 80, 128)), 0)
    add("image", "depth16", png(4, 3, 1, 16, lambda x, y: (1000 + x * 10 + y,)), 1)
    add("image", "depth8", png(4, 3, 1, 8, lambda x, y: (x + y,)), 2)
    add("image", "depth-npy", npy("<f4", [3, 4], [0.5] * 12, "<f"), 1)
    scene = ROOT / "assets" / "sample-scene"

    # json_files: 0 intrinsics, 1 camera pose, 2 calibration, 3 joint limits, 4 gripper
    add("json_files", "intrinsics", (scene / "intrinsics.json").read_bytes(), 0)
    add("json_files", "intrinsics-k", '{"K": [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]]}', 0)
    add("json_files", "camera-pose", (scene / "camera_pose.json").read_bytes(), 1)
    add("json_files", "calibration", (scene / "calibration.json").read_bytes(), 2)
    add("json_files", "eye-in-hand", json.dumps({
        "type": "eye_in_hand", "flange_from_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.05], [0, 0, 0, 1]],
        "capture_joints": [0, -0.785, 0, -2.356, 0, 1.571, 0.785]}), 2)
    add("json_files", "limits", json.dumps({
        "position_min": [-2.7, -1.8, -2.9, -3.0, -2.8, 0.5, -3.0],
        "position_max": [2.7, 1.8, 2.9, -0.1, 2.8, 4.5, 3.0],
        "velocity": [2.6] * 7, "acceleration": [10.0] * 7, "jerk": [5000.0] * 7,
        "velocity_curves": [{"offset": 0.3, "deceleration": 10.0, "lower": -2.7, "upper": 2.7}] * 7}), 3)
    add("json_files", "gripper", json.dumps({
        "half_span": 0.041, "half_thickness": 0.005, "palm_depth": 0.066, "finger_tip_depth": 0.112}), 4)

    # safetensors: 0 a single file, 1 a shard index (the target writes the shard)
    f32 = struct.pack("<6f", *range(6))
    bf16 = b"\x80\x3f" * 4
    add("safetensors", "single", safetensors([("model.a.weight", "F32", [2, 3], f32),
                                              ("model.b.bias", "BF16", [4], bf16)]), 0)
    add("safetensors", "wrong-shape", safetensors([("model.a.weight", "F32", [3, 2], f32),
                                                   ("model.c", "F16", [2], b"\0\x3c\0\x3c")]), 0)
    shard = "model-00001-of-00001.safetensors"
    add("safetensors", "index", json.dumps({"metadata": {"total_size": 32}, "weight_map": {
        "model.a.weight": shard, "model.b.bias": shard}}), 1)

    add("gguf", "tiny", gguf())

    # model_config
    for d in ["molmo-tiny", "molmo-tiny-pointer"]:
        p = FIX / d / "config.json"
        if p.is_file():
            add("model_config", d, p.read_bytes())

    # train_config
    for p in sorted((ROOT / "train" / "examples").glob("*.toml")):
        add("train_config", p.stem, p.read_bytes())

    # prism_annotation
    add("prism_annotation", "annotation", (
        "annotation_id: 3f2a\ngrasp_description: The grasp is on the handle, fingers pinching its sides.\n"
        "object_category: Mug\nobject_description: A white ceramic mug with a round handle.\n"
        "object_id: mug_0\ngrasp_id: 12\n"))
    add("prism_annotation", "escapes", 'grasp_description: "on the rim \\u00e9\\n"\nobject_id: 7\n')

    # prism_hdf5 and tar_index, from the PRISM fixture's shards
    scenes = []
    for t in sorted((FIX / "datasets" / "prism").glob("PRISM-*/*.tar")):
        with tarfile.open(t) as tf:
            for m in tf.getmembers():
                if m.isfile() and m.name.endswith(".hdf5"):
                    scenes.append((Path(m.name).name, tf.extractfile(m).read()))
    for name, data in sorted(scenes, key=lambda s: len(s[1]))[:3]:
        add("prism_hdf5", name, data)
    add("tar_index", "small", tar([("a/scene_0.hdf5", b"\x89HDF\r\n\x1a\n" + b"\0" * 40),
                                   ("b.txt", b"hello"), ("b.txt", b"second copy")]))
    add("tar_index", "empty-member", tar([("empty", b"")]))

    # request: 0 predict, 1 propose, 2 plan
    b64 = lambda b: base64.b64encode(b).decode()
    rgb = png(4, 3, 3, 8, lambda x, y: (200, 10, 10))
    depth = png(4, 3, 1, 16, lambda x, y: (600,))
    k = {"fx": 5.0, "fy": 5.0, "cx": 2.0, "cy": 1.5}
    add("request", "predict", json.dumps({
        "rgb": b64(rgb), "depth": b64(depth), "intrinsics": k, "tasks": ["pour me some tea"],
        "candidates": b64(npy("<f4", [1, 4, 4], eye, "<f"))}), 0)
    add("request", "predict-per-task", json.dumps({
        "rgb": b64(rgb), "depth": b64(depth), "intrinsics": {"K": [[5, 0, 2], [0, 5, 1.5], [0, 0, 1]]},
        "tasks": ["a", "b"], "candidates": [b64(npy("<f8", [1, 4, 4], eye, "<d"))] * 2,
        "candidates_frame": "world", "camera_pose": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}), 0)
    add("request", "propose", json.dumps({"depth": b64(depth), "intrinsics": k, "mask": b64(rgb)}), 1)
    calib = json.loads((scene / "calibration.json").read_text())
    add("request", "plan", json.dumps({
        "prediction": {"task": "t", "grasp": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1]]},
        "calibration": calib, "depth": b64(depth), "intrinsics": k}), 2)

    # parquet (pyarrow, when available)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        def parquet(table):
            buf = io.BytesIO()
            pq.write_table(table, buf, row_group_size=2)
            return buf.getvalue()

        urls = ["http://x/a.jpg", "http://x/b.jpg", "http://x/c.jpg"]
        points = pa.table({
            "image_url": urls, "image_sha256": ["0" * 64] * 3, "label": ["mug", "cup", "bowl"],
            "points": [[{"x": 10.0, "y": 20.0}], [], [{"x": 1.0, "y": 2.0}, {"x": 3.0, "y": 4.0}]],
            "count": [1, 0, 2], "collection_method": ["pointing", "counting", "pointing"]})
        add("parquet", "points", parquet(points), 0)
        add("parquet", "count", parquet(points), 1)
        cap = pa.table({"image_url": urls, "caption": ["a", "b", "c"],
                        "transcripts": [["t"], ["u", "v"], []]})
        add("parquet", "cap", parquet(cap), 2)
        capqa = pa.table({"image_url": urls, "question": ["q1", "q2", "q3"], "answer": ["a1", "a2", "a3"],
                          "messages": [["q", "a"]] * 3})
        add("parquet", "cap-qa", parquet(capqa), 3)
        add("parquet", "ask", parquet(capqa), 4)
        expl = pa.table({"image_url": urls, "question": ["q"] * 3, "response": ["r"] * 3,
                         "parsed_response": ["p"] * 3, "alt_text": [["x"]] * 3, "inline_text": [["y"]] * 3,
                         "points": [[[{"x": 1.0, "y": 2.0}]]] * 3})
        add("parquet", "explanations", parquet(expl), 5)
        qa = pa.table({"question": ["q"] * 3, "answer": [["a", "b"], ["c"], ["d"]],
                       "image": [{"bytes": rgb, "path": "x.png"}] * 3})
        add("parquet", "qa", parquet(qa), 6)
    except ImportError:
        print("make_seeds: pyarrow is not importable: the parquet target starts without seeds",
              file=sys.stderr)

    for target, files in sorted(seeds.items()):
        d = Path(out) / target
        d.mkdir(parents=True, exist_ok=True)
        for name, data in files.items():
            (d / name).write_bytes(data)
        print(f"{target}: {len(files)} seeds")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
