//! The training run's TOML config: parsing (each data source on its own, for errors that name
//! it), value checks, and the derived plans the trainer reads from it.
#![no_main]
use graspmolmo_train::config::RunConfig;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    graspmolmo_fuzz::init();
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(cfg) = RunConfig::from_toml(text) {
        let _ = cfg.check();
        let _ = cfg.optim.groups();
    }
});
