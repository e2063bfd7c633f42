#!/usr/bin/env python3
"""Writes a second fixture set in the layout of tests/fixtures (docs/testing.md, "A second
fixture set"), derived from a first one with edge cases the public set does not have, so the
fixture-driven tests can be run on a set whose counts, names, sizes and failure reasons differ:

  * datasets/prism: one test scene made unreadable (its HDF5 superblock zeroed inside the tar;
    the index marks it "corrupt" with no views, and its rows fail as "corrupt_hdf5"), and one
    test row asking for an obs its view lacks ("missing_obs"), next to the public set's
    "missing_scene" row: failures of three reasons. test.csv is rewritten in the csv.DictWriter
    dialect of the original (minimal quoting, CRLF) and test_summary recomputed (the random
    expectation with failed rows counting 0, the oracle counts).
  * grasp-match/grasp_cases.json: parse_point cases whose numbers are NaN or infinite; their
    expected values are what the reference's parse_point returns (Python's float(), run here
    with the reference's algorithm), written as the strings "nan" / "inf" / "-inf" of the fixture
    convention.
  * molmo-tiny-pointer: one decoder layer more (num_hidden_layers + 1). The new last block copies
    the previous block's norms and projections and has all-zero output projections (attn_out,
    ff_out), so it adds exactly 0 to the residual stream in every format (f32, bf16, q8, q4: a
    zero block quantizes to zero) and every stored answer of the reference holds unchanged.

  * molmo-tiny (with NumPy; copied unchanged without it): a new tiny random Molmo with another
    seed and other sizes (d 32, 3 layers, 4 query heads over 1 kv head, intermediate 96; a ViT
    48 wide with 6 heads and 9 layers, the fewest vit_layers [-2, -9] allow), its expected
    outputs computed by scripts/tiny_molmo.py, a standalone NumPy Molmo that reproduces every
    stored output of the public molmo-tiny (`tiny_molmo.py check`). molmo-train/'s gradients
    and AdamW step (the reference's autograd on the public weights) are left out, so the two
    train parity tests that compare with them skip on the variant.

Everything else is copied as it is. Only the standard library is used, and NumPy for molmo-tiny.

  python3 scripts/make_fixture_variant.py OUT [--from SRC]   # SRC: $GRASPMOLMO_FIXTURES or tests/fixtures
"""

import argparse
import csv
import hashlib
import io
import json
import math
import os
import re
import shutil
import sys
import tarfile
import xml.etree.ElementTree as ET

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from safetensors_io import read_safetensors, write_safetensors  # noqa: E402  (standard library)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def fail(msg):
    sys.exit(f"make_fixture_variant: {msg}")


def dump_json(obj, path):
    """Strict JSON with the fixture convention for non-finite floats."""

    def fix(v):
        if isinstance(v, float) and not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, list):
            return [fix(x) for x in v]
        return v

    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(fix(obj), f, indent=2, ensure_ascii=False, allow_nan=False)
        f.write("\n")
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------
# PRISM: a corrupt scene and a missing obs
# --------------------------------------------------------------------------------------------


def corrupt_member(tar_path, member):
    """Zeroes the first 4 KiB of `member`'s data in place (headers, sizes and every other
    member stay byte-identical), so no HDF5 superblock is found. Returns the new bytes."""
    with tarfile.open(tar_path) as t:
        info = t.getmember(member)
        offset, size = info.offset_data, info.size
    with open(tar_path, "r+b") as f:
        f.seek(offset)
        f.write(b"\0" * min(4096, size))
        f.seek(offset)
        return f.read(size)


def prism_variant(out):
    idx_path = os.path.join(out, "datasets", "datasets.json")
    with open(idx_path, encoding="utf-8") as f:
        idx = json.load(f)
    p = idx["prism"]
    rows = p["test_rows"]
    root = os.path.join(out, "datasets", p["root"])

    # The corrupt scene: the readable test scene with the most rows, in a tar with another
    # member (so the tar itself stays readable and its other scenes too).
    readable = [s for s in p["scenes"] if s["split"] == "test" and not s["corrupt"]]
    by_rows = sorted(
        readable,
        key=lambda s: -sum(r["scene_path"] == s["scene_path"] for r in rows),
    )
    shared_tar = [
        s for s in by_rows
        if len(next(t for t in p["tars"] if t["path"] == s["tar"])["members"]) > 1
    ]
    if not shared_tar:
        fail("no test scene shares its tar with another: cannot make a corrupt one")
    bad = shared_tar[0]
    data = corrupt_member(os.path.join(root, bad["tar"]), bad["scene_path"])
    bad["corrupt"] = True
    bad["views"] = []
    bad["sha256"] = hashlib.sha256(data).hexdigest()
    bad["n_bytes"] = len(data)

    failed_keys = [
        "category", "annotation_id", "label", "n_candidates", "width", "height",
        "label_grasp_point_px", "matcher_choice_at_label_px", "label_px_selects_label",
        "label_px_gap_px",
    ]
    extra_keys = [
        "label_matcher_point_px", "oracle_point_xml", "oracle_choice_after_xml",
        "same_description_obs",
    ]
    for r in rows:
        if r["scene_path"] == bad["scene_path"]:
            r["expected_failure"] = "corrupt_hdf5"
            for k in failed_keys:
                r[k] = None
            for k in extra_keys:
                r.pop(k, None)

    # The missing obs: a valid row of another readable scene asks for an obs past its view's.
    views = {
        (s["scene_path"], v["view_id"]): v
        for s in p["scenes"] if not s["corrupt"] for v in s["views"]
    }
    valid = [r for r in rows if r["expected_failure"] is None]
    if not valid:
        fail("no valid test row left for the missing-obs case")
    miss = valid[-1]
    view = views[(miss["scene_path"], miss["view_id"])]
    miss["obs_id"] = f"obs_{view['n_obs'] + 5}"
    miss["expected_failure"] = "missing_obs"
    n_obs = view["n_obs"]
    for k in failed_keys:
        miss[k] = None
    miss["n_candidates"] = n_obs
    miss["width"], miss["height"] = view["width"], view["height"]
    for k in extra_keys:
        miss.pop(k, None)

    # test.csv: the same rows in the original's dialect, with the changed obs id.
    csv_path = os.path.join(root, "test.csv")
    with open(csv_path, newline="", encoding="utf-8") as f:
        table = list(csv.DictReader(f))
    if len(table) != len(rows):
        fail(f"{csv_path}: {len(table)} rows, the index lists {len(rows)}")
    table[miss["row"]]["obs_id"] = miss["obs_id"]
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=p["csv_columns"], lineterminator=p["csv_line_terminator"])
    w.writeheader()
    w.writerows(table)
    with open(csv_path, "w", newline="", encoding="utf-8") as f:
        f.write(buf.getvalue())

    # The summary, recomputed from the rows.
    ok = [r for r in rows if r["expected_failure"] is None]
    n = len(rows)
    s = p["test_summary"]
    s["n_rows"] = n
    s["n_valid"] = len(ok)
    s["n_failures"] = n - len(ok)
    s["failures"] = [
        {"row": r["row"], "reason": r["expected_failure"], "scene_path": r["scene_path"],
         "view_id": r["view_id"], "obs_id": r["obs_id"]}
        for r in rows if r["expected_failure"] is not None
    ]
    inv = [1.0 / r["n_candidates"] for r in ok]
    s["random_expected_all_rows"] = sum(inv) / n
    s["random_expected_valid_rows"] = sum(inv) / len(ok)
    s["label_px_oracle_correct"] = sum(bool(r["label_px_selects_label"]) for r in ok)
    s["label_px_oracle_accuracy_all_rows"] = s["label_px_oracle_correct"] / n
    dump_json(idx, idx_path)
    return bad["scene_path"], miss["row"]


# --------------------------------------------------------------------------------------------
# parse_point: non-finite coordinates
# --------------------------------------------------------------------------------------------


def reference_parse_point(text, image_size=None):
    """GraspMolmo's parse_point (graspmolmo/inference/grasp_predictor.py) as the spec describes
    it (§2.3): the first <point>/<points> element, float() of x/y (x1/y1), optionally scaled to
    pixels. None where the reference returns None."""
    m = re.findall(r"<point.*?</point>|<points.*?</points>", text, flags=re.DOTALL)
    if not m:
        return None
    try:
        el = ET.fromstring(m[0])
    except ET.ParseError:
        return None
    if el.tag == "point":
        x, y = float(el.get("x")), float(el.get("y"))
    elif el.tag == "points":
        x, y = float(el.get("x1")), float(el.get("y1"))
    else:
        return None
    if image_size is not None:
        return [x / 100 * image_size[0], y / 100 * image_size[1]]
    return [x, y]


NON_FINITE_CASES = [
    ("nan x", '<point x="nan" y="40.6" alt="g">g</point>'),
    ("signed infinities", 'The grasp: <point x="inf" y="-inf" alt="g">g</point>'),
    ("overflow and NaN spelled out", '<point x="1e999" y="NaN" alt="g">g</point>'),
    ("points with Infinity", '<points x1="Infinity" y1="12.5" x2="3" y2="4" alt="a">a</points>'),
]


def parse_variant(out):
    path = os.path.join(out, "grasp-match", "grasp_cases.json")
    with open(path, encoding="utf-8") as f:
        cases = json.load(f)
    for _what, text in NON_FINITE_CASES:
        cases["parse_point_cases"].append({
            "text": text,
            "normalized": reference_parse_point(text),
            "pixels_640x480": reference_parse_point(text, (640, 480)),
        })
    dump_json(cases, path)
    return len(NON_FINITE_CASES)


# --------------------------------------------------------------------------------------------
# molmo-tiny-pointer: one identity layer more
# --------------------------------------------------------------------------------------------


def add_identity_layer(model_dir):
    cfg_path = os.path.join(model_dir, "config.json")
    with open(cfg_path, encoding="utf-8") as f:
        cfg = json.load(f)
    n = cfg["num_hidden_layers"]
    st = os.path.join(model_dir, "model.safetensors")
    meta, tensors = read_safetensors(st)
    prefix = f"model.transformer.blocks.{n - 1}."
    last = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    if not last:
        fail(f"{st}: no tensors {prefix}*")
    zeroed = []
    for rest, (dtype, shape, raw) in last.items():
        if rest.startswith(("attn_out.", "ff_out.")):
            raw = b"\0" * len(raw)
            zeroed.append(rest)
        tensors[f"model.transformer.blocks.{n}.{rest}"] = (dtype, shape, raw)
    if sorted(zeroed) != ["attn_out.weight", "ff_out.weight"]:
        fail(f"{st}: expected the output projections attn_out/ff_out, found {sorted(last)}")
    write_safetensors(st, meta, tensors)
    cfg["num_hidden_layers"] = n + 1
    dump_json(cfg, cfg_path)
    return n + 1


# --------------------------------------------------------------------------------------------
# molmo-tiny: other seed, other sizes (NumPy)
# --------------------------------------------------------------------------------------------

TINY_SEED = 20261224
TINY_SIZES = {
    "hidden_size": 32,
    "num_hidden_layers": 3,
    "num_attention_heads": 4,
    "num_key_value_heads": 1,
    "intermediate_size": 96,
    "image_emb_dim": 48,
    "image_num_heads": 6,
    "image_head_dim": 8,
    "image_num_layers": 9,
    "image_mlp_dim": 96,
}


def new_tiny_molmo(fixtures):
    """Replaces fixtures/molmo-tiny with a model of TINY_SEED and TINY_SIZES and its outputs."""
    try:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        import tiny_molmo
    except ImportError as e:
        print(f"make_fixture_variant: SKIPPED the new molmo-tiny ({e}; it needs NumPy): copied unchanged")
        return "copied unchanged (no NumPy)"
    fresh = os.path.join(fixtures, "molmo-tiny.new")
    c, _ = tiny_molmo.make(fresh, fixtures, TINY_SEED, TINY_SIZES)
    shutil.rmtree(os.path.join(fixtures, "molmo-tiny"))
    os.replace(fresh, os.path.join(fixtures, "molmo-tiny"))
    # The reference's gradients and AdamW step belong to the old weights (the tests that compare
    # with them skip without them).
    for name in ("grads.safetensors", "adamw_step.safetensors"):
        path = os.path.join(fixtures, "molmo-train", name)
        if os.path.exists(path):
            os.remove(path)
    return f"seed {TINY_SEED}, d {c.d}, {c.layers} layers, {c.heads}/{c.kv_heads} heads, ViT {c.v_dim} x {c.v_layers}"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", help="folder to write (must not exist)")
    ap.add_argument("--from", dest="src", help="source fixture set (default: $GRASPMOLMO_FIXTURES or tests/fixtures)")
    args = ap.parse_args()
    src = args.src or os.environ.get("GRASPMOLMO_FIXTURES") or os.path.join(ROOT, "tests", "fixtures")
    if not os.path.isdir(src):
        fail(f"{src}: no such fixture folder")
    if os.path.exists(args.out):
        fail(f"{args.out} already exists")
    tmp = args.out.rstrip("/") + ".partial"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    bad, miss = prism_variant(tmp)
    added = parse_variant(tmp)
    layers = add_identity_layer(os.path.join(tmp, "molmo-tiny-pointer"))
    tiny = new_tiny_molmo(tmp)
    os.replace(tmp, args.out)
    print(
        f"make_fixture_variant: {args.out}: corrupt scene {bad}, missing obs in test row {miss}, "
        f"{added} non-finite parse cases, molmo-tiny-pointer with {layers} layers, molmo-tiny: {tiny}"
    )


if __name__ == "__main__":
    main()
