//! The collectives over MPI (rsmpi on the system's Open MPI): CPU data-parallel runs launched by
//! `mpirun`.

use mpi::collective::SystemOperation;
use mpi::traits::*;

use super::{check_len, Collective};
use crate::{Result, TrainError};

pub struct MpiCollective {
    world: mpi::topology::SimpleCommunicator,
    /// Finalizes MPI when dropped (after the communicator).
    _universe: mpi::environment::Universe,
}

impl MpiCollective {
    pub fn init() -> Result<Self> {
        let universe = mpi::initialize().ok_or_else(|| {
            TrainError::Distributed("MPI is already initialised in this process".into())
        })?;
        Ok(Self {
            world: universe.world(),
            _universe: universe,
        })
    }
}

impl Collective for MpiCollective {
    fn rank(&self) -> usize {
        self.world.rank() as usize
    }
    fn world_size(&self) -> usize {
        self.world.size() as usize
    }
    fn all_reduce_f32(&self, buf: &mut [f32]) -> Result<()> {
        let send = buf.to_vec();
        self.world
            .all_reduce_into(&send[..], buf, SystemOperation::sum());
        Ok(())
    }
    fn all_reduce_f64(&self, buf: &mut [f64]) -> Result<()> {
        let send = buf.to_vec();
        self.world
            .all_reduce_into(&send[..], buf, SystemOperation::sum());
        Ok(())
    }
    fn reduce_scatter_f32(&self, input: &[f32], output: &mut [f32]) -> Result<()> {
        check_len(
            "reduce-scatter",
            input.len(),
            output.len(),
            self.world_size(),
        )?;
        self.world
            .reduce_scatter_block_into(input, output, SystemOperation::sum());
        Ok(())
    }
    fn all_gather_f32(&self, input: &[f32], output: &mut [f32]) -> Result<()> {
        check_len("all-gather", output.len(), input.len(), self.world_size())?;
        self.world.all_gather_into(input, output);
        Ok(())
    }
    fn broadcast_bytes(&self, buf: &mut Vec<u8>, root: usize) -> Result<()> {
        let root = self.world.process_at_rank(root as i32);
        let mut len = buf.len() as u64;
        root.broadcast_into(&mut len);
        buf.resize(len as usize, 0);
        root.broadcast_into(&mut buf[..]);
        Ok(())
    }
    fn barrier(&self) -> Result<()> {
        self.world.barrier();
        Ok(())
    }
    fn backend(&self) -> &'static str {
        "mpi"
    }
}
