//! A model folder's `config.json`: parsing, the supported-architecture checks, and the list of
//! tensors the model would ask for (built without weights), which every load validates against.
#![no_main]
use graspmolmo_model::molmo::Config;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(cfg) = Config::from_json(text) {
        let _ = cfg.vision.selected_blocks();
        let _ = graspmolmo_model::loading::expected_tensors(&cfg);
    }
});
