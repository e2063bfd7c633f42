//! Parquet shards in the Hugging Face layout (`data/*.parquet`): footers, row groups, and the
//! PixMo and question/answer rows read from them.
#![no_main]
use graspmolmo_data::datasets::parquet::QaSet;
use graspmolmo_data::datasets::pixmo::{PixmoKind, PixmoSet};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let Some((which, bytes)) = graspmolmo_fuzz::select(data, 7) else {
        return;
    };
    let dir = graspmolmo_fuzz::fresh_dir("parquet");
    std::fs::create_dir_all(dir.join("data")).expect("scratch folder");
    std::fs::write(dir.join("data/train-00000-of-00001.parquet"), bytes).expect("scratch write");
    if which == 6 {
        if let Ok(set) = QaSet::open(&dir, Some("train"), "question", "answer", "image") {
            for i in 0..set.len().min(16) {
                let _ = set.row(i);
            }
        }
        return;
    }
    let kind = PixmoKind::parse(PixmoKind::NAMES[which as usize]).expect("a known kind");
    if let Ok(set) = PixmoSet::open(kind, &dir, Some("train")) {
        for i in 0..set.len().min(16) {
            let _ = set.row(i);
        }
        let _ = set.for_each_image(|_, _| {});
    }
});
