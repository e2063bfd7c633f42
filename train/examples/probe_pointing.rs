//! Does a pointing checkpoint use its image? On held-out synthetic pointing scenes, prints the
//! mean cross-entropy of the coordinate digits with each scene's own image and with the next
//! scene's image (same text), the CE of the other target tokens, and the scale of the injected
//! image features against the token embeddings. A model that ignores the image has equal digit
//! CE both ways (about ln 10 = 2.30 per digit).
//!
//!   cargo run --release -p graspmolmo-train --example probe_pointing -- CHECKPOINT [scenes] [WxH]

use anyhow::Context;
use candle_core::{DType, Device, IndexOp, Tensor, D};
use graspmolmo_model::Molmo;
use graspmolmo_train::batch::{tokenize_with, TrainExample};
use graspmolmo_train::data::Dataset;
use graspmolmo_train::synthetic::SyntheticPointing;

/// Image features added to the token embeddings of `ex` ([tokens, hidden]).
fn injected(m: &Molmo, ex: &TrainExample) -> anyhow::Result<(Tensor, Tensor)> {
    let image = m.encode_image(&ex.image_inputs()?)?;
    let base = m.embed(std::slice::from_ref(&ex.input_ids))?;
    let x = m.inject(&base, &image)?;
    Ok((x, base))
}

/// Mean CE of the digit target tokens and of the other target tokens.
fn target_ce(
    m: &Molmo,
    ex: &TrainExample,
    tok: &graspmolmo_data::MolmoTokenizer,
) -> anyhow::Result<(f64, f64)> {
    let (x, _) = injected(m, ex)?;
    let (h, _) = m.decode_hidden(x, &mut m.new_cache(), false)?;
    let logp = candle_nn::ops::log_softmax(&m.logits(&h)?.i(0)?.to_dtype(DType::F32)?, D::Minus1)?;
    let (mut digit, mut nd, mut other, mut no) = (0.0, 0.0, 0.0, 0.0);
    for (t, (&label, &w)) in ex.labels.iter().zip(&ex.loss_mask).enumerate() {
        if w <= 0.0 {
            continue;
        }
        let ce = -(logp.i((t, label as usize))?.to_scalar::<f32>()? as f64);
        let text = tok.decode(&[label], false)?;
        if !text.is_empty() && text.chars().all(|c| c.is_ascii_digit()) {
            digit += ce;
            nd += 1.0;
        } else {
            other += ce;
            no += 1.0;
        }
    }
    Ok((digit / f64::max(nd, 1.0), other / f64::max(no, 1.0)))
}

fn norm(t: &Tensor) -> anyhow::Result<f64> {
    Ok(t.sqr()?.sum_all()?.sqrt()?.to_scalar::<f32>()? as f64)
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .context("usage: probe_pointing CHECKPOINT [scenes] [WxH]")?;
    let n: usize = args.next().map_or(Ok(30), |s| s.parse())?;
    let (w, h) = match args.next() {
        Some(s) => {
            let (a, b) = s.split_once('x').context("size is WxH")?;
            (a.parse()?, b.parse()?)
        }
        None => (64, 48),
    };
    let dev = Device::Cpu;
    let m = Molmo::from_dir(&dir, DType::F32, &dev)?;
    let p = graspmolmo_data::Processor::from_dir(&dir)?;
    let set = SyntheticPointing::new("probe", 999, n + 1, w, h);
    let (mut own, mut swapped, mut other) = (0.0, 0.0, 0.0);
    let (mut img_norm, mut emb_norm) = (0.0, 0.0);
    for i in 0..n {
        let ex = tokenize_with(&p, &set.get(i)?, 0, false, &dev)?;
        let next = tokenize_with(&p, &set.get(i + 1)?, 0, false, &dev)?;
        let mut mixed = ex.clone();
        (mixed.images, mixed.image_masks) = (next.images, next.image_masks);
        let (d, o) = target_ce(&m, &ex, &p.tokenizer)?;
        own += d;
        other += o;
        swapped += target_ce(&m, &mixed, &p.tokenizer)?.0;
        let (x, base) = injected(&m, &ex)?;
        img_norm += norm(&(x - &base)?)?;
        emb_norm += norm(&base)?;
    }
    let k = n.max(1) as f64;
    println!(
        "{n} scenes: digit CE own image {:.4}, swapped image {:.4}; other target tokens {:.4}",
        own / k,
        swapped / k,
        other / k
    );
    println!(
        "norm of the injected image features {:.4e}, of the token embeddings {:.4e}",
        img_norm / k,
        emb_norm / k
    );
    Ok(())
}
