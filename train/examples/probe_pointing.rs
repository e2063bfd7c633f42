//! Does a pointing checkpoint use its image? On held-out synthetic pointing scenes, prints the
//! cross-entropy of each coordinate digit (x and y: tens, units, tenths) with each scene's own
//! image and with the next scene's image (same text), the CE of the other target tokens, the
//! scale of the injected image features against the token embeddings, and how much the final
//! hidden state at the first x digit varies between scenes. A model that ignores the image has
//! equal digit CE both ways; one that has learned to suppress it also has a hidden state that
//! hardly varies (its standard deviation a small fraction of its mean's norm).
//!
//!   cargo run --release -p graspmolmo-train --example probe_pointing -- CHECKPOINT [scenes] [WxH]
//!       [--shapes MIN-MAX] [--background R,G,B] [--only "red circle"] [--eval N] [--dtype F,..]
//!
//! `--only` keeps the scenes that ask for that shape (as `same_prompt` trains); `--eval N` also
//! prints the greedy answers' held-out point accuracy on N such scenes and the chance level, for
//! each weight format of `--dtype f32,bf16,q8,q4` (default f32; `scenes` 0 skips the probe).

use anyhow::Context;
use candle_core::{DType, Device, IndexOp, Tensor, D};
use graspmolmo_model::{Molmo, WeightFormat};
use graspmolmo_train::batch::{tokenize_with, TrainExample};
use graspmolmo_train::data::synthetic::{SyntheticPointing, DEFAULT_SHAPES};
use graspmolmo_train::data::Dataset;
use graspmolmo_train::run::evaluate_pointing_scenes;

/// Image features added to the token embeddings of `ex` ([tokens, hidden]).
fn injected(m: &Molmo, ex: &TrainExample) -> anyhow::Result<(Tensor, Tensor)> {
    let image = m.encode_image(&ex.image_inputs()?)?;
    let base = m.embed(std::slice::from_ref(&ex.input_ids))?;
    let x = m.inject(&base, &image)?;
    Ok((x, base))
}

/// What one scene's forward pass says about its target.
struct TargetCe {
    /// CE of the first six digit tokens (x tens, units, tenths, then y).
    digits: Vec<f64>,
    /// Mean CE of the other target tokens.
    other: f64,
    /// Final hidden state at the position that predicts the first digit.
    first_digit_hidden: Vec<f32>,
    /// Norms of the injected image features and of the token embeddings.
    image_norm: f64,
    embedding_norm: f64,
}

fn target_ce(
    m: &Molmo,
    ex: &TrainExample,
    tok: &graspmolmo_data::MolmoTokenizer,
) -> anyhow::Result<TargetCe> {
    let (x, base) = injected(m, ex)?;
    let (image_norm, embedding_norm) = (norm(&(&x - &base)?)?, norm(&base)?);
    let (h, _) = m.decode_hidden(x, &mut m.new_cache(), false)?;
    let logp = candle_nn::ops::log_softmax(&m.logits(&h)?.i(0)?.to_dtype(DType::F32)?, D::Minus1)?;
    let (mut digits, mut other, mut no) = (vec![], 0.0, 0.0);
    let mut first = None;
    for (t, (&label, &w)) in ex.labels.iter().zip(&ex.loss_mask).enumerate() {
        if w <= 0.0 {
            continue;
        }
        let ce = -(logp.i((t, label as usize))?.to_scalar::<f32>()? as f64);
        let text = tok.decode(&[label], false)?;
        if !text.is_empty() && text.chars().all(|c| c.is_ascii_digit()) && digits.len() < 6 {
            first.get_or_insert(t);
            digits.push(ce);
        } else {
            other += ce;
            no += 1.0;
        }
    }
    let t = first.context("the target has no digits")?;
    Ok(TargetCe {
        digits,
        other: other / f64::max(no, 1.0),
        first_digit_hidden: h.i((0, t))?.to_dtype(DType::F32)?.to_vec1()?,
        image_norm,
        embedding_norm,
    })
}

fn norm(t: &Tensor) -> anyhow::Result<f64> {
    Ok(t.sqr()?.sum_all()?.sqrt()?.to_scalar::<f32>()? as f64)
}

fn main() -> anyhow::Result<()> {
    let usage =
        "usage: probe_pointing CHECKPOINT [scenes] [WxH] [--shapes MIN-MAX] [--background R,G,B] [--only NAME] [--eval N] [--dtype f32,bf16,q8,q4]";
    let mut positional = vec![];
    let (mut shapes, mut background) = (DEFAULT_SHAPES, None);
    let (mut only, mut eval) = (None::<String>, 0usize);
    let mut formats = vec![WeightFormat::from(DType::F32)];
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--shapes" => {
                let v = args.next().context(usage)?;
                let (a, b) = v.split_once('-').context("--shapes is MIN-MAX")?;
                shapes = (a.parse()?, b.parse()?);
            }
            "--background" => {
                let v = args.next().context(usage)?;
                let c: Vec<u8> = v
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()
                    .context("--background is R,G,B")?;
                background = Some(
                    <[u8; 3]>::try_from(c)
                        .ok()
                        .context("--background is R,G,B")?,
                );
            }
            "--only" => only = Some(args.next().context(usage)?),
            "--eval" => eval = args.next().context(usage)?.parse().context("--eval N")?,
            "--dtype" => {
                formats = args
                    .next()
                    .context(usage)?
                    .split(',')
                    .map(|f| {
                        WeightFormat::parse(f)
                            .with_context(|| format!("--dtype {f}: not f32, bf16, f16, q8 or q4"))
                    })
                    .collect::<anyhow::Result<_>>()?;
            }
            _ => positional.push(a),
        }
    }
    let dir = positional.first().context(usage)?;
    let n: usize = positional.get(1).map_or(Ok(30), |s| s.parse())?;
    let (w, h) = match positional.get(2) {
        Some(s) => {
            let (a, b) = s.split_once('x').context("size is WxH")?;
            (a.parse()?, b.parse()?)
        }
        None => (64, 48),
    };
    let dev = Device::Cpu;
    let p = graspmolmo_data::Processor::from_dir(dir)?;
    let set = SyntheticPointing::new("probe", 999, usize::MAX, w, h)
        .with_shapes(shapes.0, shapes.1)
        .with_background(background);
    let scenes: Vec<usize> = (0..)
        .filter(|&i| {
            only.as_ref().is_none_or(|o| {
                let sc = set.scene(i);
                sc.shapes[sc.target].name() == *o
            })
        })
        .take(n.max(eval) + 1)
        .collect();
    if n > 0 {
        probe(
            &Molmo::from_dir(dir, formats[0], &dev)?,
            &p,
            &set,
            &scenes[..=n],
            &dev,
        )?;
    }
    if eval > 0 {
        let held_out = &scenes[..eval];
        let chance = held_out.iter().map(|&i| set.target_share(i)).sum::<f64>() / eval as f64;
        for &format in &formats {
            let m = Molmo::from_dir(dir, format, &dev)
                .with_context(|| format!("loading {dir} as {}", format.name()))?;
            let acc = evaluate_pointing_scenes(&m, &p, &set, held_out, &dev)?;
            println!(
                "held-out point accuracy ({}, greedy, {eval} scenes): {:.1}% (chance {:.1}%)",
                format.name(),
                100.0 * acc,
                100.0 * chance
            );
        }
    }
    Ok(())
}

/// Digit CE with own and swapped images, feature norms and hidden-state spread over `scenes`
/// (each scene's image swapped with the next one's; the last only lends its image).
fn probe(
    m: &Molmo,
    p: &graspmolmo_data::Processor,
    set: &SyntheticPointing,
    scenes: &[usize],
    dev: &Device,
) -> anyhow::Result<()> {
    let n = scenes.len() - 1;
    let (mut own, mut swapped, mut other) = ([0.0; 6], [0.0; 6], 0.0);
    let (mut img_norm, mut emb_norm) = (0.0, 0.0);
    let mut hidden = vec![];
    for i in 0..n {
        let ex = tokenize_with(p, &set.get(scenes[i])?, 0, false, dev)?;
        let next = tokenize_with(p, &set.get(scenes[i + 1])?, 0, false, dev)?;
        let mut mixed = ex.clone();
        (mixed.images, mixed.image_masks) = (next.images, next.image_masks);
        let a = target_ce(m, &ex, &p.tokenizer)?;
        let b = target_ce(m, &mixed, &p.tokenizer)?;
        for (k, (x, y)) in a.digits.iter().zip(&b.digits).enumerate() {
            own[k] += x;
            swapped[k] += y;
        }
        other += a.other;
        hidden.push(a.first_digit_hidden);
        img_norm += a.image_norm;
        emb_norm += a.embedding_norm;
    }
    let k = n.max(1) as f64;
    let row = |v: [f64; 6]| {
        v.iter()
            .map(|c| format!("{:.3}", c / k))
            .collect::<Vec<_>>()
            .join(" ")
    };
    println!("{n} scenes, digit CE (x tens units tenths, y tens units tenths):");
    println!("  own image     {}", row(own));
    println!("  swapped image {}", row(swapped));
    println!("other target tokens: CE {:.4}", other / k);
    println!(
        "norm of the injected image features {:.4e}, of the token embeddings {:.4e}",
        img_norm / k,
        emb_norm / k
    );
    // Spread of the hidden state that predicts the first x digit, across scenes.
    let hs = Tensor::new(hidden, dev)?; // [n, hidden]
    let mean = hs.mean_keepdim(0)?;
    let spread = (hs
        .broadcast_sub(&mean)?
        .sqr()?
        .sum_all()?
        .to_scalar::<f32>()? as f64
        / k)
        .sqrt();
    println!(
        "hidden state before the first digit: |mean| {:.4}, std across scenes {:.4} ({:.2}% of |mean|)",
        norm(&mean)?,
        spread,
        100.0 * spread / norm(&mean)?.max(1e-12)
    );
    Ok(())
}
