//! Distributed training: how the job was launched (torchrun, Slurm, MPI, or a single process),
//! and the collectives the data-parallel step needs behind one small interface, with existing
//! engines underneath: MPI over Debian's Open MPI for CPU runs (feature `mpi`), NCCL on the GPU
//! (feature `nccl`, its unique id shared over MPI or TCP). No collective algorithm is written here.
//! A job of several ranks ends within a bounded time when one freezes ([`watchdog`]).

#[cfg(feature = "mpi")]
mod mpi_comm;
#[cfg(feature = "nccl")]
mod nccl_comm;
pub mod parallel;
pub mod rendezvous;
pub mod watchdog;

use serde::Serialize;

use crate::{Result, TrainError};

/// The collectives of a data-parallel step. Buffers are host `f32`/`f64` slices; every rank
/// calls each collective in the same order with buffers of the same length.
pub trait Collective {
    fn rank(&self) -> usize;
    fn world_size(&self) -> usize;
    /// Element-wise sum over ranks, in place.
    fn all_reduce_f32(&self, buf: &mut [f32]) -> Result<()>;
    fn all_reduce_f64(&self, buf: &mut [f64]) -> Result<()>;
    /// `input` holds `world_size` equal blocks; rank r gets the sum over ranks of block r.
    fn reduce_scatter_f32(&self, input: &[f32], output: &mut [f32]) -> Result<()>;
    /// Rank r's `input` lands in block r of every rank's `output`.
    fn all_gather_f32(&self, input: &[f32], output: &mut [f32]) -> Result<()>;
    /// `root`'s bytes on every rank (the length travels first).
    fn broadcast_bytes(&self, buf: &mut Vec<u8>, root: usize) -> Result<()>;
    fn barrier(&self) -> Result<()>;
    /// What carries the collectives (`single`, `mpi`, `nccl`).
    fn backend(&self) -> &'static str;
    /// The optimizer step this rank is on, for the heartbeat of [`watchdog::Watched`].
    fn set_step(&self, _step: u64) {}
}

/// One process: every collective is the identity.
#[derive(Debug, Default, Clone, Copy)]
pub struct SingleProcess;

impl Collective for SingleProcess {
    fn rank(&self) -> usize {
        0
    }
    fn world_size(&self) -> usize {
        1
    }
    fn all_reduce_f32(&self, _: &mut [f32]) -> Result<()> {
        Ok(())
    }
    fn all_reduce_f64(&self, _: &mut [f64]) -> Result<()> {
        Ok(())
    }
    fn reduce_scatter_f32(&self, input: &[f32], output: &mut [f32]) -> Result<()> {
        check_len("reduce-scatter", input.len(), output.len(), 1)?;
        output.copy_from_slice(input);
        Ok(())
    }
    fn all_gather_f32(&self, input: &[f32], output: &mut [f32]) -> Result<()> {
        check_len("all-gather", output.len(), input.len(), 1)?;
        output.copy_from_slice(input);
        Ok(())
    }
    fn broadcast_bytes(&self, _: &mut Vec<u8>, _: usize) -> Result<()> {
        Ok(())
    }
    fn barrier(&self) -> Result<()> {
        Ok(())
    }
    fn backend(&self) -> &'static str {
        "single"
    }
}

/// Seconds from the environment variable `var` (`get` is `std::env::var` outside tests):
/// `None` when unset; a finite number above zero, or zero too where `zero_means` says what zero
/// does (it is named in the error).
pub(crate) fn seconds_var(
    get: impl Fn(&str) -> Option<String>,
    var: &str,
    zero_means: Option<&str>,
) -> Result<Option<f64>> {
    let Some(t) = get(var) else {
        return Ok(None);
    };
    t.trim()
        .parse::<f64>()
        .ok()
        .filter(|s| s.is_finite() && (*s > 0.0 || (zero_means.is_some() && *s == 0.0)))
        .map(Some)
        .ok_or_else(|| {
            TrainError::Distributed(match zero_means {
                None => format!("{var}={t:?} is not a positive number of seconds"),
                Some(zero) => format!("{var}={t:?} is not a number of seconds (0 {zero})"),
            })
        })
}

/// `big == small * world`, or an error naming the collective.
fn check_len(what: &str, big: usize, small: usize, world: usize) -> Result<()> {
    if big != small * world {
        return Err(TrainError::Distributed(format!(
            "{what}: buffers of {big} and {small} elements do not fit {world} ranks"
        )));
    }
    Ok(())
}

/// Who started the processes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Launcher {
    Single,
    Torchrun,
    Slurm,
    Mpi,
}

/// The launch as the environment describes it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Launch {
    pub launcher: Launcher,
    pub rank: usize,
    pub world_size: usize,
    /// Rank on this node: the GPU a rank uses.
    pub local_rank: usize,
    /// torchrun's `MASTER_ADDR`/`MASTER_PORT`, or Slurm's first node.
    pub master_addr: Option<String>,
    pub master_port: Option<u16>,
}

impl std::fmt::Display for Launch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:?} launch: rank {} of {}, local rank {}",
            self.launcher, self.rank, self.world_size, self.local_rank
        )?;
        if let Some(a) = &self.master_addr {
            write!(f, ", master {a}")?;
            if let Some(p) = self.master_port {
                write!(f, ":{p}")?;
            }
        }
        Ok(())
    }
}

/// The first host of a Slurm node list (`node[03-05,07],gpu1` -> `node03`).
pub fn first_slurm_host(list: &str) -> Option<String> {
    let mut depth = 0i32;
    let mut end = list.len();
    for (i, c) in list.char_indices() {
        match c {
            '[' => depth += 1,
            ']' => depth -= 1,
            ',' if depth == 0 => {
                end = i;
                break;
            }
            _ => {}
        }
    }
    let first = list[..end].trim();
    match first.split_once('[') {
        None => (!first.is_empty()).then(|| first.to_string()),
        Some((prefix, rest)) => {
            let start = rest.trim_end_matches(']').split([',', '-']).next()?;
            Some(format!("{prefix}{start}"))
        }
    }
}

/// Reads the launch from environment variables (`get` is `std::env::var` outside tests):
/// torchrun (`RANK`, `LOCAL_RANK`, `WORLD_SIZE`, `MASTER_ADDR`, `MASTER_PORT`), MPI
/// (`OMPI_COMM_WORLD_*`, `PMI_RANK`/`PMI_SIZE`), Slurm (`SLURM_PROCID`, `SLURM_NTASKS`,
/// `SLURM_LOCALID`, the first host of `SLURM_NODELIST`), else a single process.
pub fn detect(get: impl Fn(&str) -> Option<String>) -> Result<Launch> {
    let num = |var: &str| -> Result<Option<usize>> {
        match get(var) {
            None => Ok(None),
            Some(v) => v.trim().parse().map(Some).map_err(|_| {
                TrainError::Distributed(format!("{var}={v:?} is not a non-negative integer"))
            }),
        }
    };
    let launch = if let (Some(rank), Some(world)) = (num("RANK")?, num("WORLD_SIZE")?) {
        let port = match get("MASTER_PORT") {
            None => None,
            Some(p) => Some(p.trim().parse::<u16>().map_err(|_| {
                TrainError::Distributed(format!("MASTER_PORT={p:?} is not a port"))
            })?),
        };
        Launch {
            launcher: Launcher::Torchrun,
            rank,
            world_size: world,
            local_rank: num("LOCAL_RANK")?.unwrap_or(0),
            master_addr: get("MASTER_ADDR"),
            master_port: port,
        }
    } else if let (Some(rank), Some(world)) = (
        num("OMPI_COMM_WORLD_RANK")?.or(num("PMI_RANK")?),
        num("OMPI_COMM_WORLD_SIZE")?.or(num("PMI_SIZE")?),
    ) {
        Launch {
            launcher: Launcher::Mpi,
            rank,
            world_size: world,
            local_rank: num("OMPI_COMM_WORLD_LOCAL_RANK")?
                .or(num("MPI_LOCALRANKID")?)
                .unwrap_or(0),
            master_addr: None,
            master_port: None,
        }
    } else if let (Some(rank), Some(world)) = (num("SLURM_PROCID")?, num("SLURM_NTASKS")?) {
        Launch {
            launcher: Launcher::Slurm,
            rank,
            world_size: world,
            local_rank: num("SLURM_LOCALID")?.unwrap_or(0),
            master_addr: get("SLURM_NODELIST")
                .or_else(|| get("SLURM_JOB_NODELIST"))
                .and_then(|l| first_slurm_host(&l)),
            master_port: None,
        }
    } else {
        Launch {
            launcher: Launcher::Single,
            rank: 0,
            world_size: 1,
            local_rank: 0,
            master_addr: None,
            master_port: None,
        }
    };
    if launch.world_size == 0 || launch.rank >= launch.world_size {
        return Err(TrainError::Distributed(format!(
            "{launch}: the rank must be below the world size"
        )));
    }
    Ok(launch)
}

/// The collectives for a launch on `device`: one process needs none; CPU runs of several go
/// over MPI (launched by `mpirun`, built with the `mpi` feature), CUDA runs over NCCL (any
/// launcher, built with the `nccl` feature).
pub fn connect(launch: &Launch, device: &candle_core::Device) -> Result<Box<dyn Collective>> {
    if launch.world_size == 1 {
        return Ok(Box::new(SingleProcess));
    }
    if device.is_cuda() {
        return nccl_collective(launch, device);
    }
    if !device.is_cpu() {
        return Err(TrainError::Distributed(format!(
            "{launch}: runs of several processes on {device:?} are not supported (NCCL on CUDA, \
             MPI on the CPU)"
        )));
    }
    match launch.launcher {
        Launcher::Mpi => mpi_collective(launch),
        _ => Err(TrainError::Distributed(format!(
            "{launch}: CPU runs of several processes go over MPI; launch them with `mpirun -np N graspmolmo-train ...` \
             (a binary built with `--features mpi`)"
        ))),
    }
}

#[cfg(feature = "mpi")]
fn mpi_collective(launch: &Launch) -> Result<Box<dyn Collective>> {
    let c = mpi_comm::MpiCollective::init()?;
    if c.rank() != launch.rank || c.world_size() != launch.world_size {
        return Err(TrainError::Distributed(format!(
            "MPI says rank {} of {}, the environment {launch}",
            c.rank(),
            c.world_size()
        )));
    }
    Ok(Box::new(c))
}

#[cfg(not(feature = "mpi"))]
fn mpi_collective(launch: &Launch) -> Result<Box<dyn Collective>> {
    Err(TrainError::Distributed(format!(
        "{launch}: this graspmolmo-train was built without MPI; rebuild with `--features mpi` \
         (needs Open MPI: apt-get install libopenmpi-dev openmpi-bin libclang-dev)"
    )))
}

#[cfg(feature = "nccl")]
fn nccl_collective(launch: &Launch, device: &candle_core::Device) -> Result<Box<dyn Collective>> {
    Ok(Box::new(nccl_comm::NcclCollective::connect(
        launch, device,
    )?))
}

#[cfg(not(feature = "nccl"))]
fn nccl_collective(launch: &Launch, _: &candle_core::Device) -> Result<Box<dyn Collective>> {
    Err(TrainError::Distributed(format!(
        "{launch}: GPU runs of several processes go over NCCL; this graspmolmo-train was built \
         without it: rebuild with `--features nccl` (see docs/gpu.md)"
    )))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| m.get(k).cloned()
    }

    #[test]
    fn launchers_are_detected_from_their_variables() {
        let l = detect(env(&[])).unwrap();
        assert_eq!((l.launcher, l.world_size), (Launcher::Single, 1));
        let l = detect(env(&[
            ("RANK", "3"),
            ("WORLD_SIZE", "8"),
            ("LOCAL_RANK", "1"),
            ("MASTER_ADDR", "10.0.0.2"),
            ("MASTER_PORT", "29500"),
        ]))
        .unwrap();
        assert_eq!(l.launcher, Launcher::Torchrun);
        assert_eq!((l.rank, l.world_size, l.local_rank), (3, 8, 1));
        assert_eq!(l.master_port, Some(29500));
        let l = detect(env(&[
            ("OMPI_COMM_WORLD_RANK", "1"),
            ("OMPI_COMM_WORLD_SIZE", "2"),
            ("OMPI_COMM_WORLD_LOCAL_RANK", "1"),
            ("SLURM_PROCID", "1"),
            ("SLURM_NTASKS", "2"),
        ]))
        .unwrap();
        assert_eq!(
            l.launcher,
            Launcher::Mpi,
            "MPI wins inside a Slurm allocation"
        );
        let l = detect(env(&[
            ("SLURM_PROCID", "5"),
            ("SLURM_NTASKS", "16"),
            ("SLURM_LOCALID", "5"),
            ("SLURM_NODELIST", "gpu[03-05,07],login1"),
        ]))
        .unwrap();
        assert_eq!(l.launcher, Launcher::Slurm);
        assert_eq!(l.master_addr.as_deref(), Some("gpu03"));
        assert_eq!(first_slurm_host("a1,b2"), Some("a1".into()));
        assert_eq!(first_slurm_host("n[1-2]"), Some("n1".into()));
        let e = detect(env(&[("RANK", "x"), ("WORLD_SIZE", "2")])).unwrap_err();
        assert!(e.to_string().contains("RANK"), "{e}");
        let e = detect(env(&[("RANK", "2"), ("WORLD_SIZE", "2")])).unwrap_err();
        assert!(e.to_string().contains("below the world size"), "{e}");
    }

    #[test]
    fn several_cpu_processes_need_mpi() {
        let l = detect(env(&[("RANK", "0"), ("WORLD_SIZE", "2")])).unwrap();
        let e = connect(&l, &candle_core::Device::Cpu).err().unwrap();
        assert!(e.to_string().contains("mpirun"), "{e}");
    }
}
