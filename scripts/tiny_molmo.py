#!/usr/bin/env python3
"""A standalone NumPy Molmo (float64) for making tiny-model fixture sets with other seeds and sizes.

The fixture README (tests/fixtures/README.md, "molmo-tiny") describes the tiny model in words and
says that a standalone re-implementation written from that description reproduced every tensor
of the reference (Hugging Face `MolmoForCausalLM`, float32) within 1e-6 of its max-abs. This is
such a re-implementation, written from that description (not from our Rust code), so that a
second `molmo-tiny` with other random weights and other sizes can have expected values that do
not come from the code under test:

  check [FIXTURES]     recomputes every stored output of FIXTURES/molmo-tiny (hidden states, ViT
                       features, pooled and projected image features, logits, top-10, logsumexp,
                       greedy tokens and margins) from its weights and compares them with the
                       reference's: the proof that this generator computes what the reference does
  make OUT [--from FIXTURES] [--seed S] [--hidden D ...]
                       writes a complete molmo-tiny folder (config.json, model.safetensors stored
                       as bfloat16 like the public one, the two *_outputs.safetensors, outputs.json,
                       and the tokenizer/processor files copied) with new random weights

Inputs are the public set's: the image prompt is FIXTURES/preprocess/img_640x480.safetensors (the
reference processor's output), the text prompt's ids those of molmo-tiny/outputs.json. Needs
NumPy (the test peers' venv has it: scripts/test.sh). Used by scripts/make_fixture_variant.py.
"""

import argparse
import json
import math
import os
import shutil
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from safetensors_io import read_safetensors, write_safetensors  # noqa: E402  (standard library)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GREEDY_STEPS = 20
COPIED = [
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "preprocessor_config.json",
    "generation_config.json",
]


def fail(msg):
    sys.exit(f"tiny_molmo: {msg}")


# ---- safetensors with NumPy --------------------------------------------------------------------

DTYPES = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "I32": np.int32, "U8": np.uint8}


def load(path):
    """Every tensor of a safetensors file as a NumPy array (bfloat16 widened to float32, exact),
    read with scripts/safetensors_io.py."""
    _, tensors = read_safetensors(path)
    out = {}
    for name, (dtype, shape, raw) in tensors.items():
        if dtype == "BF16":
            arr = (np.frombuffer(raw, dtype="<u2").astype(np.uint32) << 16).view(np.float32)
        elif dtype in DTYPES:
            arr = np.frombuffer(raw, dtype=np.dtype(DTYPES[dtype]).newbyteorder("<"))
        else:
            fail(f"{path}: tensor {name}: dtype {dtype} not handled")
        out[name] = arr.reshape(shape)
    return out


def to_bf16_bits(a):
    """float32 -> bfloat16 bit patterns, round to nearest even (what torch's .to(bfloat16) does)."""
    u = np.ascontiguousarray(a, dtype=np.float32).view(np.uint32).astype(np.uint64)
    u = (u + 0x7FFF + ((u >> 16) & 1)) >> 16
    return u.astype("<u2")


def save(path, tensors, meta=None):
    """Writes {name: (dtype, array)} atomically, with make_fixture_variant's writer."""
    raw = {}
    for name, (dtype, arr) in tensors.items():
        if dtype == "BF16":
            data = to_bf16_bits(arr).tobytes()
        else:
            data = np.ascontiguousarray(arr, dtype=np.dtype(DTYPES[dtype]).newbyteorder("<")).tobytes()
        raw[name] = (dtype, list(arr.shape), data)
    write_safetensors(path, meta, raw)


# ---- the model ------------------------------------------------------------------------------------


class Cfg:
    """The sizes the forward needs, from a molmo-tiny config.json (HF keys + the vision override)."""

    def __init__(self, cfg):
        v = dict(cfg.get("vision_backbone_effective", {}))
        v.update(cfg.get("vision_backbone_override", {}))
        self.d = cfg["hidden_size"]
        self.layers = cfg["num_hidden_layers"]
        self.heads = cfg["num_attention_heads"]
        self.kv_heads = cfg["num_key_value_heads"]
        self.inter = cfg["intermediate_size"]
        self.eps = cfg["layer_norm_eps"]
        self.theta = cfg["rope_theta"]
        self.vocab = cfg["embedding_size"]
        self.v_dim = v["image_emb_dim"]
        self.v_heads = v["image_num_heads"]
        self.v_kv_heads = v.get("image_num_key_value_heads", self.v_heads)
        self.v_head_dim = v["image_head_dim"]
        self.v_layers = v["image_num_layers"]
        self.v_mlp = v["image_mlp_dim"]
        self.v_eps = v.get("image_norm_eps", 1e-5)
        hard = cfg.get("hardcoded_full_molmo_config", {})
        self.vit_layers = hard.get("vit_layers", [-2, -9])
        if self.v_kv_heads != self.v_heads:
            fail("image_num_key_value_heads != image_num_heads is not implemented")


def layer_norm(x, w, b, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def rms_norm(x, w, eps):
    return x / np.sqrt((x * x).mean(-1, keepdims=True) + eps) * w


def softmax(x, axis=-1):
    e = np.exp(x - x.max(axis, keepdims=True))
    return e / e.sum(axis, keepdims=True)


def silu(x):
    return x / (1.0 + np.exp(-x))


def linear(x, w, b=None):
    y = x @ w.T
    return y if b is None else y + b


class Molmo:
    def __init__(self, cfg, weights):
        self.c = cfg
        self.w = {k: v.astype(np.float64) for k, v in weights.items()}

    def p(self, name):
        try:
            return self.w[name]
        except KeyError:
            fail(f"model.safetensors has no tensor {name}")

    # -- vision --
    def vit(self, crop):
        """One crop [576, 588] -> the list of every block's output [577, v_dim]."""
        c, P = self.c, "model.vision_backbone.image_vit."
        x = crop @ self.p(P + "patch_embedding.weight").T
        x = np.concatenate([self.p(P + "class_embedding")[None], x], 0) + self.p(P + "positional_embedding")
        x = layer_norm(x, self.p(P + "pre_ln.weight"), self.p(P + "pre_ln.bias"), c.v_eps)
        hidden = []
        for i in range(c.v_layers):
            B = f"{P}transformer.resblocks.{i}."
            h = layer_norm(x, self.p(B + "attention_norm.weight"), self.p(B + "attention_norm.bias"), c.v_eps)
            q, k, v = (linear(h, self.p(f"{B}attention.w{n}.weight"), self.p(f"{B}attention.w{n}.bias")) for n in "qkv")
            n_tok, hd = x.shape[0], c.v_head_dim
            q, k, v = (t.reshape(n_tok, c.v_heads, hd).transpose(1, 0, 2) for t in (q, k, v))
            a = softmax(q @ k.transpose(0, 2, 1) / math.sqrt(hd)) @ v
            a = a.transpose(1, 0, 2).reshape(n_tok, c.v_heads * hd)
            x = x + linear(a, self.p(B + "attention.wo.weight"), self.p(B + "attention.wo.bias"))
            h = layer_norm(x, self.p(B + "ffn_norm.weight"), self.p(B + "ffn_norm.bias"), c.v_eps)
            h = linear(h, self.p(B + "feed_forward.w1.weight"), self.p(B + "feed_forward.w1.bias"))
            h = h * (1.0 / (1.0 + np.exp(-1.702 * h)))  # quick_gelu
            x = x + linear(h, self.p(B + "feed_forward.w2.weight"), self.p(B + "feed_forward.w2.bias"))
            hidden.append(x)
        return hidden

    def image_features(self, images, masks):
        """images [T, 576, 588], masks [T, 576] -> dict of the stored intermediate tensors."""
        c, V = self.c, "model.vision_backbone."
        feats = []
        for t in range(images.shape[0]):
            hidden = self.vit(images[t].astype(np.float64))
            f = np.concatenate([hidden[i] for i in c.vit_layers], -1)  # [577, 2 v_dim]
            if np.all(images[t] == -1.0):
                f = f * 0.0
            feats.append(f)
        feats = np.stack(feats)  # [T, 577, 2 v_dim]
        cls, feats = feats[:, 0], feats[:, 1:]
        selected = feats.copy()
        m = masks.astype(np.float64)[..., None]
        pad = self.p(V + "pad_embed")
        feats = feats + pad[0] * (m == 0) + pad[1] * ((m < 1) & (m != 0))
        T, n, ch = feats.shape
        g = int(round(math.sqrt(n)))
        grid = feats.reshape(T, g // 2, 2, g // 2, 2, ch).transpose(0, 1, 3, 2, 4, 5)
        win = grid.reshape(T * (g // 2) ** 2, 4, ch)  # members (2r,2c) (2r,2c+1) (2r+1,2c) (2r+1,2c+1)
        P = V + "image_pooling_2d."
        q = linear(win.mean(1, keepdims=True), self.p(P + "wq.weight"), self.p(P + "wq.bias"))
        k = linear(win, self.p(P + "wk.weight"), self.p(P + "wk.bias"))
        v = linear(win, self.p(P + "wv.weight"), self.p(P + "wv.bias"))
        N, hd = win.shape[0], c.v_head_dim
        q, k, v = (a.reshape(N, -1, c.v_heads, hd).transpose(0, 2, 1, 3) for a in (q, k, v))
        a = softmax(q @ k.transpose(0, 1, 3, 2) / math.sqrt(hd)) @ v  # [N, heads, 1, hd]
        a = a.transpose(0, 2, 1, 3).reshape(N, c.v_heads * hd)
        pooled = linear(a, self.p(P + "wo.weight"), self.p(P + "wo.bias"))
        R = V + "image_projector."
        proj = linear(silu(linear(pooled, self.p(R + "w1.weight"))) * linear(pooled, self.p(R + "w3.weight")), self.p(R + "w2.weight"))
        cells = (g // 2) ** 2
        return {
            "selected": selected,
            "cls": cls,
            "pooled": pooled.reshape(T, cells, -1),
            "features": proj.reshape(T, cells, -1),
        }

    # -- language model --
    def rope(self, start, L):
        hd = self.c.d // self.c.heads
        # The reference's table arithmetic is float32 (inv_freq, positions x inv_freq).
        inv = (1.0 / (np.float32(self.c.theta) ** (np.arange(0, hd, 2, dtype=np.float32) / np.float32(hd)))).astype(np.float32)
        f = np.arange(start, start + L, dtype=np.float32)[:, None] * inv[None]
        emb = np.concatenate([f, f], -1).astype(np.float64)
        return np.cos(emb), np.sin(emb)

    def hidden(self, ids, image_features=None, image_input_idx=None, cache=None):
        """ids [L] (after the positions `cache` holds, if any) -> the list of every block's input
        plus the output after ln_f, [L, d] each. `cache` (a list, filled on the first call) keeps
        each layer's keys and values, so that a greedy step computes its one new position."""
        c, P = self.c, "model.transformer."
        table = np.concatenate([self.p(P + "wte.embedding"), self.p(P + "wte.new_embedding")], 0)
        x = table[np.where(ids == -1, 0, ids)]
        if image_features is not None:
            feats = image_features.reshape(-1, c.d)
            idx = image_input_idx.reshape(-1)
            keep = idx >= 0
            x[idx[keep]] += feats[keep]
        cache = [] if cache is None else cache
        start = cache[0][0].shape[1] if cache else 0
        L, hd = len(ids), c.d // c.heads
        cos, sin = self.rope(start, L)
        # Query i (position start + i) sees keys 0 ..= start + i.
        causal = np.triu(np.full((L, start + L), -np.inf), start + 1)
        group = c.heads // c.kv_heads
        out = []
        for i in range(c.layers):
            out.append(x)
            B = f"{P}blocks.{i}."
            h = rms_norm(x, self.p(B + "attn_norm.weight"), c.eps)
            qkv = linear(h, self.p(B + "att_proj.weight"), self.p(B + "att_proj.bias"))
            q = qkv[:, : c.d].reshape(L, c.heads, hd)
            k = qkv[:, c.d : c.d + c.kv_heads * hd].reshape(L, c.kv_heads, hd)
            v = qkv[:, c.d + c.kv_heads * hd :].reshape(L, c.kv_heads, hd)

            def rot(t):
                half = hd // 2
                r = np.concatenate([-t[..., half:], t[..., :half]], -1)
                return t * cos[:, None] + r * sin[:, None]

            q, k = rot(q), rot(k)
            # [kv_heads, positions, hd], before the GQA repeat
            k, v = k.transpose(1, 0, 2), v.transpose(1, 0, 2)
            if len(cache) > i:
                k = np.concatenate([cache[i][0], k], 1)
                v = np.concatenate([cache[i][1], v], 1)
                cache[i] = (k, v)
            else:
                cache.append((k, v))
            k = np.repeat(k, group, axis=0)  # repeat_interleave: query head h uses kv head h // group
            v = np.repeat(v, group, axis=0)
            a = softmax(q.transpose(1, 0, 2) @ k.transpose(0, 2, 1) / math.sqrt(hd) + causal) @ v
            x = x + linear(a.transpose(1, 0, 2).reshape(L, c.d), self.p(B + "attn_out.weight"))
            h = rms_norm(x, self.p(B + "ff_norm.weight"), c.eps)
            u = linear(h, self.p(B + "ff_proj.weight"))
            half = u.shape[-1] // 2
            x = x + linear(silu(u[:, half:]) * u[:, :half], self.p(B + "ff_out.weight"))
        out.append(rms_norm(x, self.p(P + "ln_f.weight"), c.eps))
        return out

    def logits(self, h):
        return h @ self.p("model.transformer.ff_out.weight").T


def top_ids(row, k):
    """The ids of the k largest values of `row`, largest first, the lowest id first among equals."""
    part = np.argpartition(-row, k)[:k]
    return part[np.lexsort((part, -row[part]))]


def prompt_outputs(model, ids, image=None, positions=None):
    """The stored outputs of one prompt: hidden states, logits at positions, top-10 and logsumexp
    everywhere, greedy tokens and margins."""
    out = {"input_ids": ("I64", ids)}
    feats = idx = None
    if image is not None:
        f = model.image_features(image["images"], image["image_masks"])
        T = image["images"].shape[0]
        crops = np.array([0, T - 1], dtype=np.int64)
        out["vit_features_crops"] = ("I64", crops)
        out["vit_selected_layers_features"] = ("F32", f["selected"][crops])
        out["vit_cls"] = ("F32", f["cls"])
        out["pooled_features"] = ("F32", f["pooled"])
        out["image_features"] = ("F32", f["features"])
        feats, idx = f["features"], image["image_input_idx"]
    cache = []
    hs = model.hidden(ids, feats, idx, cache)
    out["hidden_states"] = ("F32", np.stack(hs))
    last = hs[-1]
    L = len(ids)
    positions = np.array(positions if positions is not None else [L - 1], dtype=np.int64)
    out["logits_positions"] = ("I64", positions)
    out["logits_at_positions"] = ("F32", model.logits(last[positions]))
    top_v, top_i, lse = [], [], []
    for s in range(0, L, 64):
        lg = model.logits(last[s : s + 64])
        top_i.append(np.stack([top_ids(row, 10) for row in lg]))
        top_v.append(np.take_along_axis(lg, top_i[-1], 1))
        mx = lg.max(1, keepdims=True)
        lse.append((mx + np.log(np.exp(lg - mx).sum(1, keepdims=True)))[:, 0])
    out["logits_top10_values"] = ("F32", np.concatenate(top_v))
    out["logits_top10_ids"] = ("I64", np.concatenate(top_i))
    out["logits_logsumexp"] = ("F32", np.concatenate(lse))
    # Greedy with the keys and values of the prompt kept (the reference's tokens are the same
    # with the cache and with full no-cache forwards, fixture README).
    toks, margins, lg = [], [], model.logits(last[-1])
    for _ in range(GREEDY_STEPS):
        top2 = top_ids(lg, 2)
        toks.append(int(top2[0]))
        margins.append(float(lg[top2[0]] - lg[top2[1]]))
        lg = model.logits(model.hidden(np.array([top2[0]], dtype=np.int64), cache=cache)[-1][-1])
    out["greedy_new_tokens"] = ("I64", np.array(toks, dtype=np.int64))
    out["greedy_margins"] = ("F32", np.array(margins))
    return out


def read_prompts(fixtures, model_dir):
    with open(os.path.join(model_dir, "outputs.json"), encoding="utf-8") as f:
        outputs = json.load(f)
    ip = outputs["image_prompt"]
    image = load(os.path.join(fixtures, ip["preprocess_fixture"]))
    text_ids = np.array(outputs["text_prompt"]["input_ids"], dtype=np.int64)
    return outputs, image, text_ids


def compute(fixtures, model_dir):
    with open(os.path.join(model_dir, "config.json"), encoding="utf-8") as f:
        cfg = json.load(f)
    model = Molmo(Cfg(cfg), load(os.path.join(model_dir, "model.safetensors")))
    outputs, image, text_ids = read_prompts(fixtures, model_dir)
    ip = outputs["image_prompt"]
    img = prompt_outputs(model, image["input_ids"].astype(np.int64), image, ip.get("logits_positions"))
    txt = prompt_outputs(model, text_ids, None, outputs["text_prompt"].get("logits_positions"))
    return outputs, img, txt


# ---- check: against the reference's stored outputs ---------------------------------------------


def check(fixtures):
    model_dir = os.path.join(fixtures, "molmo-tiny")
    _, img, txt = compute(fixtures, model_dir)
    worst, bad = 0.0, []
    for name, got in (("image_prompt_outputs", img), ("text_prompt_outputs", txt)):
        ref = load(os.path.join(model_dir, name + ".safetensors"))
        for key, want in sorted(ref.items()):
            if key not in got:
                bad.append(f"{name}/{key}: not computed")
                continue
            g = got[key][1]
            if tuple(g.shape) != tuple(want.shape):
                bad.append(f"{name}/{key}: shape {list(g.shape)}, reference {list(want.shape)}")
            elif want.dtype.kind in "iu":
                if key == "logits_top10_ids":
                    # Ranks 2..10 may swap at exact float32 ties of the reference; rank 1 may not.
                    ok = np.array_equal(g[:, 0], want[:, 0]) and np.array_equal(np.sort(g, 1), np.sort(want, 1))
                else:
                    ok = np.array_equal(g, want)
                if not ok:
                    bad.append(f"{name}/{key}: differs ({int((g != want).sum())} entries)")
            else:
                scale = max(float(np.abs(want).max()), 1e-30)
                rel = float(np.abs(g - want).max()) / scale
                worst = max(worst, rel)
                if rel > 1e-5:
                    bad.append(f"{name}/{key}: max diff {rel:.2e} of its max-abs (tolerance 1e-5)")
    if bad:
        fail(f"{model_dir}: the NumPy model does not reproduce the reference:\n  " + "\n  ".join(bad))
    print(f"tiny_molmo check: {model_dir}: every stored output reproduced (worst {worst:.1e} of max-abs; tokens exact)")


# ---- make: a new random model and its outputs ----------------------------------------------------


def random_weights(cfg, rng):
    """Every tensor random like the public set's: weights N(0, 1/fan_in), norm weights 1 + N(0, 0.1),
    biases N(0, 0.1), embeddings N(0, 1), the head N(0, 4/d), class/positional/pad embeddings
    N(0, 0.25); then rounded to bfloat16 (the stored values are the model)."""
    c = Cfg(cfg)
    w = {}

    def lin(name, out_f, in_f, bias=False):
        w[name + ".weight"] = rng.normal(0, 1 / math.sqrt(in_f), (out_f, in_f))
        if bias:
            w[name + ".bias"] = rng.normal(0, 0.1, out_f)

    def norm(name, n, bias=False):
        w[name + ".weight"] = 1 + rng.normal(0, 0.1, n)
        if bias:
            w[name + ".bias"] = rng.normal(0, 0.1, n)

    V = "model.vision_backbone."
    I = V + "image_vit."
    w[I + "patch_embedding.weight"] = rng.normal(0, 1 / math.sqrt(588), (c.v_dim, 588))
    w[I + "class_embedding"] = rng.normal(0, 0.5, c.v_dim)
    w[I + "positional_embedding"] = rng.normal(0, 0.5, (577, c.v_dim))
    norm(I + "pre_ln", c.v_dim, True)
    vh = c.v_heads * c.v_head_dim
    for i in range(c.v_layers):
        B = f"{I}transformer.resblocks.{i}."
        norm(B + "attention_norm", c.v_dim, True)
        for n in "qkv":
            lin(f"{B}attention.w{n}", vh, c.v_dim, True)
        lin(B + "attention.wo", c.v_dim, vh, True)
        norm(B + "ffn_norm", c.v_dim, True)
        lin(B + "feed_forward.w1", c.v_mlp, c.v_dim, True)
        lin(B + "feed_forward.w2", c.v_dim, c.v_mlp, True)
    ch = c.v_dim * len(c.vit_layers)
    w[V + "pad_embed"] = rng.normal(0, 0.5, (2, ch))
    for n in "qkv":
        lin(f"{V}image_pooling_2d.w{n}", vh, ch, True)
    lin(V + "image_pooling_2d.wo", c.v_dim, vh, True)
    half = c.inter // 2
    lin(V + "image_projector.w1", half, c.v_dim)
    lin(V + "image_projector.w3", half, c.v_dim)
    lin(V + "image_projector.w2", c.d, half)
    T = "model.transformer."
    hd = c.d // c.heads
    w[T + "wte.embedding"] = rng.normal(0, 1, (c.vocab, c.d))
    w[T + "wte.new_embedding"] = rng.normal(0, 1, (128, c.d))
    for i in range(c.layers):
        B = f"{T}blocks.{i}."
        norm(B + "attn_norm", c.d)
        lin(B + "att_proj", c.d + 2 * c.kv_heads * hd, c.d, True)
        lin(B + "attn_out", c.d, c.d)
        norm(B + "ff_norm", c.d)
        lin(B + "ff_proj", c.inter, c.d)
        lin(B + "ff_out", c.d, half)
    norm(T + "ln_f", c.d)
    w[T + "ff_out.weight"] = rng.normal(0, 2 / math.sqrt(c.d), (c.vocab, c.d))
    return {k: (np.asarray(v, dtype=np.float32)) for k, v in w.items()}


def bf16_round(a):
    return (to_bf16_bits(a).astype(np.uint32) << 16).view(np.float32).reshape(a.shape)


def make(out, fixtures, seed, sizes):
    src = os.path.join(fixtures, "molmo-tiny")
    if os.path.exists(out):
        fail(f"{out} already exists")
    with open(os.path.join(src, "config.json"), encoding="utf-8") as f:
        cfg = json.load(f)
    for key in ("hidden_size", "num_hidden_layers", "num_attention_heads", "num_key_value_heads", "intermediate_size"):
        if sizes.get(key) is not None:
            cfg[key] = sizes[key]
    vis = {k: v for k, v in sizes.items() if k.startswith("image_") and v is not None}
    if "image_num_heads" in vis:  # the ViT has no GQA: as many kv heads as heads
        vis["image_num_key_value_heads"] = vis["image_num_heads"]
    cfg["vision_backbone_override"].update(vis)
    cfg["vision_backbone_effective"].update(vis)
    c = Cfg(cfg)
    if c.d % c.heads or c.heads % c.kv_heads or (c.d // c.heads) % 2 or c.inter % 2:
        fail("hidden_size must split into an even head_dim over the heads, and the heads over the kv heads")
    if c.v_layers < max(-i for i in c.vit_layers):
        fail(f"image_num_layers must be at least {max(-i for i in c.vit_layers)} (vit_layers {c.vit_layers})")
    cfg["init_seed"] = seed
    cfg["_comment"] = (
        f"Tiny random Molmo made by scripts/make_fixture_variant.py (scripts/tiny_molmo.py, NumPy float64) "
        f"with seed {seed}, in the layout of the public molmo-tiny; weights stored as bfloat16, outputs "
        f"computed in float64 from exactly those values."
    )
    rng = np.random.default_rng(seed)
    weights = {k: bf16_round(v) for k, v in random_weights(cfg, rng).items()}
    tmp = out.rstrip("/") + ".partial"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    for name in COPIED:
        shutil.copy2(os.path.join(src, name), tmp)
    with open(os.path.join(tmp, "config.json"), "w", encoding="utf-8") as f:
        json.dump(cfg, f, indent=1)
        f.write("\n")
    save(os.path.join(tmp, "model.safetensors"), {k: ("BF16", v) for k, v in weights.items()}, {"format": "pt"})
    shutil.copy2(os.path.join(src, "outputs.json"), tmp)  # the prompts, read back by compute()
    outputs, img, txt = compute(fixtures, tmp)
    save(os.path.join(tmp, "image_prompt_outputs.safetensors"), img)
    save(os.path.join(tmp, "text_prompt_outputs.safetensors"), txt)
    outputs["produced_with"] = {
        "generator": "scripts/tiny_molmo.py (NumPy float64, checked against the public molmo-tiny)",
        "init_seed": seed,
        "dtype": "float64 compute, bf16-stored weights",
    }
    outputs["n_params"] = int(sum(v.size for v in weights.values()))
    for key, o in (("image_prompt", img), ("text_prompt", txt)):
        p = outputs[key]
        p["greedy_new_tokens"] = [int(t) for t in o["greedy_new_tokens"][1]]
        p["greedy_min_margin"] = float(np.min(o["greedy_margins"][1]))
        p.pop("greedy_text", None)
        p["shapes"] = {k: list(v[1].shape) for k, v in o.items()}
    with open(os.path.join(tmp, "outputs.json"), "w", encoding="utf-8") as f:
        json.dump(outputs, f, indent=1, ensure_ascii=False)
        f.write("\n")
    os.replace(tmp, out)
    return c, outputs


SIZE_FLAGS = {
    "hidden": "hidden_size",
    "layers": "num_hidden_layers",
    "heads": "num_attention_heads",
    "kv_heads": "num_key_value_heads",
    "intermediate": "intermediate_size",
    "vision_width": "image_emb_dim",
    "vision_heads": "image_num_heads",
    "vision_head_dim": "image_head_dim",
    "vision_layers": "image_num_layers",
    "vision_mlp": "image_mlp_dim",
}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    ch = sub.add_parser("check", help="reproduce the stored outputs of FIXTURES/molmo-tiny")
    ch.add_argument("fixtures", nargs="?", help="default: $GRASPMOLMO_FIXTURES or tests/fixtures")
    mk = sub.add_parser("make", help="write a new molmo-tiny folder")
    mk.add_argument("out")
    mk.add_argument("--from", dest="fixtures", help="default: $GRASPMOLMO_FIXTURES or tests/fixtures")
    mk.add_argument("--seed", type=int, default=20261224)
    for flag in SIZE_FLAGS:
        mk.add_argument("--" + flag.replace("_", "-"), dest=flag, type=int)
    args = ap.parse_args()
    fixtures = args.fixtures or os.environ.get("GRASPMOLMO_FIXTURES") or os.path.join(ROOT, "tests", "fixtures")
    if not os.path.isdir(os.path.join(fixtures, "molmo-tiny")):
        fail(f"{fixtures}: no molmo-tiny folder")
    if args.cmd == "check":
        check(fixtures)
    else:
        sizes = {SIZE_FLAGS[k]: getattr(args, k) for k in SIZE_FLAGS}
        c, outputs = make(args.out, fixtures, args.seed, sizes)
        print(
            f"tiny_molmo make: {args.out}: seed {args.seed}, d {c.d}, {c.layers} layers, {c.heads}/{c.kv_heads} heads, "
            f"vision {c.v_dim} x {c.v_layers} layers; greedy min margins "
            f"{outputs['image_prompt']['greedy_min_margin']:.3g} (image), {outputs['text_prompt']['greedy_min_margin']:.3g} (text)"
        )


if __name__ == "__main__":
    main()
