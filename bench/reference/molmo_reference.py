"""Time the PyTorch reference Molmo (the Hugging Face remote code of allenai/Molmo-7B-D-0924)
on a model folder written by `graspmolmo bench write-model`, stage by stage, as
`graspmolmo bench model --json` does. Prints one JSON object. A benchmark tool only: nothing
in graspmolmo-rs runs Python.

The inputs are the reference processor's own output for the benchmark image and prompt
(`tests/fixtures/preprocess/img_640x480.safetensors`, a golden fixture), so the reference's
image preprocessing (which needs TensorFlow) is not run or timed here.
"""

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time

CODE_FILES = ["config_molmo.py", "modeling_molmo.py"]


def load_reference_package(code_dir):
    """Import the remote code as a package (modeling_molmo imports config_molmo relatively)."""
    root = tempfile.mkdtemp(prefix="molmo_ref_")
    pkg = os.path.join(root, "molmo_ref")
    os.makedirs(pkg)
    for f in CODE_FILES:
        src = os.path.join(code_dir, f)
        if not os.path.exists(src):
            sys.exit(f"error: {src} is missing (the remote code folder needs {', '.join(CODE_FILES)})")
        shutil.copy(src, pkg)
    open(os.path.join(pkg, "__init__.py"), "w").close()
    sys.path.insert(0, root)
    import molmo_ref.config_molmo as cfg_mod
    import molmo_ref.modeling_molmo as model_mod

    return cfg_mod, model_mod


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--code", required=True, help="folder with config_molmo.py and modeling_molmo.py")
    ap.add_argument("--model", required=True, help="folder written by `graspmolmo bench write-model`")
    ap.add_argument("--inputs", required=True, help="the reference processor's output (safetensors)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--new-tokens", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dtype", choices=["f32", "bf16"], default="f32")
    args = ap.parse_args()

    import torch
    from safetensors import safe_open
    from safetensors.torch import load_file
    from transformers import GenerationConfig, GenerationMixin

    torch.set_num_threads(args.threads)
    cfg_mod, model_mod = load_reference_package(args.code)
    with open(os.path.join(args.model, "config.json")) as f:
        cfg_json = json.load(f)
    config = cfg_mod.MolmoConfig(**cfg_json)
    dtype = {"f32": torch.float32, "bf16": torch.bfloat16}[args.dtype]

    t = time.perf_counter()
    # transformers >= 4.50 no longer gives every PreTrainedModel `generate`; the remote code
    # predates that, so the mixin is added back here.
    causal_lm = type("MolmoForCausalLM", (model_mod.MolmoForCausalLM, GenerationMixin), {})
    model = causal_lm(config).eval()
    params = dict(model.named_parameters())
    # Copied one tensor at a time, so the peak is the model plus one tensor (as ours loads).
    with safe_open(os.path.join(args.model, "model.safetensors"), "pt") as f:
        names = set(f.keys())
        missing = sorted(set(params) - names)
        unexpected = sorted(names - set(params))
        if missing or unexpected:
            sys.exit(f"error: weights do not match the reference model: missing {missing[:5]}, unexpected {unexpected[:5]}")
        with torch.no_grad():
            for name in names:
                params[name].copy_(f.get_tensor(name))
    model = model.to(dtype)
    load_s = time.perf_counter() - t

    raw = load_file(args.inputs)
    batch = {
        "input_ids": raw["input_ids"].long()[None],
        "images": raw["images"].to(dtype)[None],
        "image_input_idx": raw["image_input_idx"].long()[None],
        "image_masks": raw["image_masks"].to(dtype)[None],
    }
    seq_len, crops = batch["input_ids"].shape[1], batch["images"].shape[1]
    out = {
        "seq_len": seq_len,
        "crops": crops,
        "new_tokens": args.new_tokens,
        "vision_s": [],
        "prefill_s": [],
        "first_token_s": [],
        "decode_ms_per_token": [],
        "load_s": load_s,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "dtype": args.dtype,
    }

    class Clock:
        """A generation streamer that notes when the prompt and each new token arrive."""

        def __init__(self):
            self.times = []

        def put(self, value):
            self.times.append(time.perf_counter())

        def end(self):
            pass

    def generate(n):
        """(seconds to the first token, seconds per token after it) of one greedy generate."""
        gc = GenerationConfig(max_new_tokens=n, min_new_tokens=n, do_sample=False, use_cache=True)
        clock = Clock()
        t = time.perf_counter()
        model.generate_from_batch(batch, gc, streamer=clock)
        # put() is called with the prompt, then once per new token.
        tokens = clock.times[1:]
        if len(tokens) != n:
            sys.exit(f"error: the streamer saw {len(tokens)} tokens, not {n}")
        return tokens[0] - t, (tokens[-1] - tokens[0]) / max(n - 1, 1)

    backbone = model.model.vision_backbone
    with torch.inference_mode():
        for _ in range(args.runs):
            t = time.perf_counter()
            features = backbone(batch["images"], batch["image_masks"])
            out["vision_s"].append(time.perf_counter() - t)
            # The decoder alone over the prompt: the vision tower answers with the features
            # just computed, as `graspmolmo bench model` gives its decoder the encoded image.
            real_forward = backbone.forward
            backbone.forward = lambda *a, **k: features
            try:
                t = time.perf_counter()
                model(
                    input_ids=batch["input_ids"],
                    images=batch["images"],
                    image_masks=batch["image_masks"],
                    image_input_idx=batch["image_input_idx"],
                    last_logits_only=True,
                )
                out["prefill_s"].append(time.perf_counter() - t)
            finally:
                backbone.forward = real_forward
            first, per_token = generate(1 + args.new_tokens)
            out["first_token_s"].append(first)
            out["decode_ms_per_token"].append(1e3 * per_token)
            print(f"reference run: vision {out['vision_s'][-1]:.2f} s, prefill {out['prefill_s'][-1]:.2f} s, "
                  f"first token {first:.2f} s, decode {out['decode_ms_per_token'][-1]:.0f} ms/token",
                  file=sys.stderr)
    out["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps(out))


if __name__ == "__main__":
    main()
