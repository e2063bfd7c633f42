//! The collectives over NCCL (cudarc's bindings) on candle's own CUDA stream, so they are
//! ordered with the kernels that produced the gradients. The step's flat vectors live in host
//! memory ([`crate::flat`]); each collective moves them through one device bucket of at most
//! [`BUCKET_BYTES`] at a time. The unique id comes over MPI when `mpirun` launched the job
//! (built with `mpi`), else over TCP from rank 0 ([`super::rendezvous`]).

use std::sync::Arc;

use candle_core::Device;
use cudarc::driver::{CudaSlice, CudaStream, DeviceRepr, ValidAsZeroBits};
use cudarc::nccl::safe::{Comm, Id, NcclType, ReduceOp};

use super::rendezvous::{Rendezvous, ID_BYTES};
use super::{check_len, Collective, Launch, Launcher};
use crate::{Result, TrainError};

/// Device staging per collective call: 64 MiB.
pub const BUCKET_BYTES: usize = 64 << 20;

pub struct NcclCollective {
    comm: Comm,
    stream: Arc<CudaStream>,
    rank: usize,
    world: usize,
    /// The MPI environment that carried the id, kept alive for the job's length.
    _mpi: Option<Box<dyn Collective>>,
}

fn nccl(what: &str, e: impl std::fmt::Debug) -> TrainError {
    TrainError::Distributed(format!("NCCL {what}: {e:?}"))
}

impl NcclCollective {
    /// Joins the job's NCCL communicator on `device` (this rank's GPU).
    pub fn connect(launch: &Launch, device: &Device) -> Result<Self> {
        let cuda = device.as_cuda_device()?;
        let stream = cuda.cuda_stream();
        let (id, mpi) = if launch.launcher == Launcher::Mpi {
            let mpi = super::mpi_collective(launch)?;
            let mut bytes = if launch.rank == 0 {
                unique_id_bytes(&Id::new().map_err(|e| nccl("unique id", e))?)
            } else {
                Vec::new()
            };
            mpi.broadcast_bytes(&mut bytes, 0)?;
            (id_from_bytes(&bytes)?, Some(mpi))
        } else {
            let rv = Rendezvous::from_launch(launch, |k| std::env::var(k).ok())?;
            let id = if launch.rank == 0 {
                // Listen before creating the id, so a port in use fails before any GPU work.
                let server = rv.listen()?;
                let id = Id::new().map_err(|e| nccl("unique id", e))?;
                let bytes: [u8; ID_BYTES] = unique_id_bytes(&id)
                    .try_into()
                    .map_err(|_| nccl("unique id", "not 128 bytes"))?;
                server.serve(&bytes, launch.world_size)?;
                id
            } else {
                id_from_bytes(&rv.fetch(launch.rank, launch.world_size)?)?
            };
            (id, None)
        };
        let comm =
            Comm::from_rank(stream.clone(), launch.rank, launch.world_size, id).map_err(|e| {
                nccl(
                    &format!("init of rank {} of {}", launch.rank, launch.world_size),
                    e,
                )
            })?;
        Ok(Self {
            comm,
            stream,
            rank: launch.rank,
            world: launch.world_size,
            _mpi: mpi,
        })
    }

    fn sync(&self) -> Result<()> {
        self.stream
            .synchronize()
            .map_err(|e| nccl("stream synchronize", e))
    }

    fn staging<T: DeviceRepr + ValidAsZeroBits>(&self, len: usize) -> Result<CudaSlice<T>> {
        self.stream
            .alloc_zeros::<T>(len.max(1))
            .map_err(|e| nccl("staging buffer", e))
    }

    fn all_reduce<T: NcclType + DeviceRepr + ValidAsZeroBits>(&self, buf: &mut [T]) -> Result<()> {
        let bucket = (BUCKET_BYTES / std::mem::size_of::<T>()).min(buf.len());
        let mut dev = self.staging::<T>(bucket)?;
        for chunk in buf.chunks_mut(bucket.max(1)) {
            let mut view = dev.slice_mut(0..chunk.len());
            self.stream
                .memcpy_htod(chunk, &mut view)
                .map_err(|e| nccl("copy to device", e))?;
            self.comm
                .all_reduce_in_place(&mut view, &ReduceOp::Sum)
                .map_err(|e| nccl("all-reduce", e))?;
            self.stream
                .memcpy_dtoh(&view, chunk)
                .map_err(|e| nccl("copy to host", e))?;
            self.sync()?;
        }
        Ok(())
    }
}

fn unique_id_bytes(id: &Id) -> Vec<u8> {
    id.internal().iter().map(|&c| c as u8).collect()
}

fn id_from_bytes(bytes: &[u8]) -> Result<Id> {
    let internal: [std::ffi::c_char; ID_BYTES] = bytes
        .iter()
        .map(|&b| b as std::ffi::c_char)
        .collect::<Vec<_>>()
        .try_into()
        .map_err(|_| {
            nccl(
                "unique id",
                format!("{} bytes, not {ID_BYTES}", bytes.len()),
            )
        })?;
    Ok(Id::uninit(internal))
}

impl Collective for NcclCollective {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world_size(&self) -> usize {
        self.world
    }
    fn all_reduce_f32(&self, buf: &mut [f32]) -> Result<()> {
        self.all_reduce(buf)
    }
    fn all_reduce_f64(&self, buf: &mut [f64]) -> Result<()> {
        self.all_reduce(buf)
    }
    fn reduce_scatter_f32(&self, input: &[f32], output: &mut [f32]) -> Result<()> {
        check_len("reduce-scatter", input.len(), output.len(), self.world)?;
        let n = output.len();
        let len = (BUCKET_BYTES / 4 / self.world).min(n).max(1);
        let mut send = self.staging::<f32>(len * self.world)?;
        let mut recv = self.staging::<f32>(len)?;
        for o in (0..n).step_by(len) {
            let m = len.min(n - o);
            for r in 0..self.world {
                let mut view = send.slice_mut(r * m..(r + 1) * m);
                self.stream
                    .memcpy_htod(&input[r * n + o..r * n + o + m], &mut view)
                    .map_err(|e| nccl("copy to device", e))?;
            }
            let src = send.slice(0..m * self.world);
            let mut dst = recv.slice_mut(0..m);
            self.comm
                .reduce_scatter(&src, &mut dst, &ReduceOp::Sum)
                .map_err(|e| nccl("reduce-scatter", e))?;
            self.stream
                .memcpy_dtoh(&dst, &mut output[o..o + m])
                .map_err(|e| nccl("copy to host", e))?;
            self.sync()?;
        }
        Ok(())
    }
    fn all_gather_f32(&self, input: &[f32], output: &mut [f32]) -> Result<()> {
        check_len("all-gather", output.len(), input.len(), self.world)?;
        let n = input.len();
        let len = (BUCKET_BYTES / 4 / self.world).min(n).max(1);
        let mut send = self.staging::<f32>(len)?;
        let mut recv = self.staging::<f32>(len * self.world)?;
        let mut host = vec![0f32; len * self.world];
        for o in (0..n).step_by(len) {
            let m = len.min(n - o);
            let mut src = send.slice_mut(0..m);
            self.stream
                .memcpy_htod(&input[o..o + m], &mut src)
                .map_err(|e| nccl("copy to device", e))?;
            let mut dst = recv.slice_mut(0..m * self.world);
            self.comm
                .all_gather(&src, &mut dst)
                .map_err(|e| nccl("all-gather", e))?;
            self.stream
                .memcpy_dtoh(&dst, &mut host[..m * self.world])
                .map_err(|e| nccl("copy to host", e))?;
            self.sync()?;
            for r in 0..self.world {
                output[r * n + o..r * n + o + m].copy_from_slice(&host[r * m..(r + 1) * m]);
            }
        }
        Ok(())
    }
    fn broadcast_bytes(&self, buf: &mut Vec<u8>, root: usize) -> Result<()> {
        let mut len = self
            .stream
            .clone_htod(&[buf.len() as u64])
            .map_err(|e| nccl("copy to device", e))?;
        self.comm
            .broadcast_in_place(&mut len, root as i32)
            .map_err(|e| nccl("broadcast", e))?;
        let n = self
            .stream
            .clone_dtoh(&len)
            .map_err(|e| nccl("copy to host", e))?[0] as usize;
        buf.resize(n, 0);
        if n == 0 {
            return Ok(());
        }
        let mut dev = self
            .stream
            .clone_htod(&buf[..])
            .map_err(|e| nccl("copy to device", e))?;
        self.comm
            .broadcast_in_place(&mut dev, root as i32)
            .map_err(|e| nccl("broadcast", e))?;
        self.stream
            .memcpy_dtoh(&dev, &mut buf[..])
            .map_err(|e| nccl("copy to host", e))?;
        self.sync()
    }
    fn barrier(&self) -> Result<()> {
        // NCCL has no barrier; a one-element all-reduce that every rank waits for is one.
        self.all_reduce(&mut [0f32])
    }
    fn backend(&self) -> &'static str {
        "nccl"
    }
}
