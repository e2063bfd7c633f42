//! The logging setup of the two binaries (`graspmolmo`, `graspmolmo-train`): `tracing` events to
//! stderr at `warn`, `info` with `-v`, `debug` with `-vv`; `RUST_LOG` overrides the level.

/// Installs the stderr subscriber for `verbose` (the count of `-v` flags). Call once, early in
/// `main`; a second call leaves the first subscriber in place.
pub fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| default.into());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}
