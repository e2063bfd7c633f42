//! The `graspmolmo` application: the command-line tool (`main.rs`, subcommands in `cli/`) and
//! the paper's benchmarks over datasets (`eval`). The predictor library is `graspmolmo-predict`
//! and the HTTP service `graspmolmo-serve`, both re-exported here (`graspmolmo_infer::matcher`
//! is `graspmolmo_predict::matcher`, `graspmolmo_infer::serve` is `graspmolmo_serve`).

pub mod eval;

pub use graspmolmo_predict::*;
pub use graspmolmo_serve as serve;
