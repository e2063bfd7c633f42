"""Ours and the PyTorch reference on the same mid-size synthetic Molmo, same image and prompt,
in one run (reference, ours for each dtype, reference again), printed as one table of ratios.

    bench/reference/setup.sh                      # the reference's venv, from PyPI
    bench/reference/.venv/bin/python bench/reference/side_by_side.py --code DIR

`--code` is a folder with the reference's remote code (`config_molmo.py`, `modeling_molmo.py`
of allenai/Molmo-7B-D-0924). Ratio = reference / ours: above 1 we are faster (or smaller).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))


def run_json(cmd, env=None):
    print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
    p = subprocess.run(cmd, stdout=subprocess.PIPE, env=env, text=True)
    if p.returncode != 0:
        sys.exit(f"error: {cmd[0]} exited with {p.returncode}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def med(v):
    return statistics.median(v) if v else float("nan")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--code", required=True, help="the reference's remote code folder")
    ap.add_argument("--graspmolmo", default=os.path.join(ROOT, "target/release/graspmolmo"))
    ap.add_argument("--model-dir", default=os.path.join(HERE, ".model-mid-f32"),
                    help="where the synthetic mid-size model is written once and reused")
    ap.add_argument("--image", default=os.path.join(ROOT, "tests/fixtures/preprocess/img_640x480.png"))
    ap.add_argument("--inputs", default=os.path.join(ROOT, "tests/fixtures/preprocess/img_640x480.safetensors"),
                    help="the reference processor's output for --image (a golden fixture)")
    ap.add_argument("--tokenizer", default=os.path.join(ROOT, "tests/fixtures/molmo-tiny"))
    ap.add_argument("--dtypes", default="f32,bf16,q8,q4", help="our formats to time, comma-separated")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--new-tokens", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="print the raw results as one JSON object")
    args = ap.parse_args()

    if not os.path.exists(args.graspmolmo):
        sys.exit(f"error: {args.graspmolmo} not found (cargo build --release -p graspmolmo-infer)")
    if not os.path.exists(os.path.join(args.model_dir, "model.safetensors")):
        subprocess.run([args.graspmolmo, "bench", "write-model", "--tokenizer", args.tokenizer,
                        "--out", args.model_dir], check=True)
    env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads), OMP_NUM_THREADS=str(args.threads))
    reference = [sys.executable, os.path.join(HERE, "molmo_reference.py"), "--code", args.code,
                 "--model", args.model_dir, "--inputs", args.inputs, "--runs", str(args.runs),
                 "--new-tokens", str(args.new_tokens), "--threads", str(args.threads)]
    refs = [run_json(reference, env)]
    ours = {}
    for dtype in args.dtypes.split(","):
        ours[dtype] = run_json([args.graspmolmo, "bench", "model", "--tokenizer", args.tokenizer,
                                "--image", args.image, "--config", os.path.join(args.model_dir, "config.json"),
                                "--runs", str(args.runs), "--new-tokens", str(args.new_tokens),
                                "--dtype", dtype, "--json"], env)
    refs.append(run_json(reference, env))

    # Each reference process's medians, then the median over the processes.
    ref = {
        "vision_s": med([med(r["vision_s"]) for r in refs]),
        "prefill_s": med([med(r["prefill_s"]) for r in refs]),
        "first_token_s": med([med(r["first_token_s"]) for r in refs]),
        "decode_ms": med([med(r["decode_ms_per_token"]) for r in refs]),
        "peak_rss_gib": med([r["peak_rss_bytes"] / 2**30 for r in refs]),
    }
    rows = {}
    for dtype, o in ours.items():
        # The reference is given the processor's output, so our preprocessing is left out of
        # the like-with-like figure (it is printed beside it).
        no_pre = [f - p for f, p in zip(o["first_token_s"], o["preprocess_s"])]
        rows[dtype] = {
            "vision_s": med(o["vision_s"]),
            "prefill_s": med(o["prefill_s"]),
            "first_token_s": med(no_pre),
            "first_token_with_preprocess_s": med(o["first_token_s"]),
            "decode_ms": 1e3 / med(o["decode_tokens_per_s"]),
            "peak_rss_gib": (o.get("peak_rss_bytes") or float("nan")) / 2**30,
        }
    if args.json:
        print(json.dumps({"reference": ref, "reference_runs": refs, "ours": rows, "ours_runs": ours}))
        return

    print(f"mid-size synthetic Molmo, 640x480 image, {refs[0]['seq_len']} tokens, {refs[0]['crops']} crops, "
          f"{args.threads} threads, medians of {args.runs} runs; reference: torch {refs[0]['torch']}, f32, "
          f"two processes (before and after ours)")
    head = "| stage | reference f32 | " + " | ".join(f"ours {d} | ratio" for d in rows) + " |"
    print(head)
    print("|" + "---|" * (2 + 2 * len(rows)))
    for key, label, unit in [
        ("vision_s", "vision encoding", "s"),
        ("prefill_s", "decoder over the prompt (image features given)", "s"),
        ("first_token_s", "image inputs to first token (vision + prefill + argmax)", "s"),
        ("decode_ms", f"decode ({args.new_tokens} tokens), ms/token", "ms"),
        ("peak_rss_gib", "peak RSS", "GiB"),
    ]:
        cells = [f"{ref[key]:.2f} {unit}"]
        for r in rows.values():
            cells += [f"{r[key]:.2f} {unit}", f"{ref[key] / r[key]:.2f}"]
        print(f"| {label} | " + " | ".join(cells) + " |")
    print("ratio = reference / ours (> 1: ours faster or smaller). Our preprocessing, not in the "
          "reference figures: " + ", ".join(
              f"{d} {1e3 * (r['first_token_with_preprocess_s'] - r['first_token_s']):.0f} ms" for d, r in rows.items()))


if __name__ == "__main__":
    main()
