//! How the NCCL unique id reaches every rank when MPI did not launch the job (torchrun, Slurm):
//! rank 0 serves its 128 bytes over TCP on the master address, the others fetch them, all
//! within a timeout, and every failure names the address. torchrun's agent already listens on
//! `MASTER_PORT`, so the rendezvous takes the port after it unless `GRASPMOLMO_NCCL_PORT` says.

use std::collections::BTreeSet;
use std::io::{ErrorKind, Read, Write};
use std::net::{TcpListener, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use super::Launch;
use crate::{Result, TrainError};

/// Bytes of an NCCL unique id (`ncclUniqueId`).
pub const ID_BYTES: usize = 128;
/// The rendezvous port when neither `GRASPMOLMO_NCCL_PORT` nor `MASTER_PORT` is set.
pub const DEFAULT_PORT: u16 = 29501;
/// Seconds every rank waits for the others unless `GRASPMOLMO_NCCL_TIMEOUT` says.
pub const DEFAULT_TIMEOUT_S: u64 = 300;
const MAGIC: &[u8; 8] = b"GMNCCL01";

/// Where rank 0 serves the id, and how long everyone waits.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rendezvous {
    pub host: String,
    pub port: u16,
    pub timeout: Duration,
}

impl Rendezvous {
    /// From the launch and the environment (`get` is `std::env::var` outside tests): the host
    /// is `GRASPMOLMO_NCCL_ADDR`, else the launch's master address; the port
    /// `GRASPMOLMO_NCCL_PORT`, else `MASTER_PORT + 1`, else [`DEFAULT_PORT`].
    pub fn from_launch(launch: &Launch, get: impl Fn(&str) -> Option<String>) -> Result<Self> {
        let host = get("GRASPMOLMO_NCCL_ADDR")
            .or_else(|| launch.master_addr.clone())
            .ok_or_else(|| {
                TrainError::Distributed(format!(
                    "{launch}: no address for the NCCL rendezvous; set MASTER_ADDR (or \
                     GRASPMOLMO_NCCL_ADDR) to rank 0's host"
                ))
            })?;
        let port = match get("GRASPMOLMO_NCCL_PORT") {
            Some(p) => p.trim().parse::<u16>().map_err(|_| {
                TrainError::Distributed(format!("GRASPMOLMO_NCCL_PORT={p:?} is not a port"))
            })?,
            None => match launch.master_port {
                Some(p) => p.checked_add(1).ok_or_else(|| {
                    TrainError::Distributed(format!(
                        "MASTER_PORT={p} leaves no port after it; set GRASPMOLMO_NCCL_PORT"
                    ))
                })?,
                None => DEFAULT_PORT,
            },
        };
        let timeout = super::seconds_var(&get, "GRASPMOLMO_NCCL_TIMEOUT", None)?.map_or(
            Duration::from_secs(DEFAULT_TIMEOUT_S),
            Duration::from_secs_f64,
        );
        Ok(Self {
            host,
            port,
            timeout,
        })
    }

    pub fn address(&self) -> String {
        format!("{}:{}", self.host, self.port)
    }

    /// Rank 0's side: listens on every interface at the rendezvous port.
    pub fn listen(&self) -> Result<RendezvousServer> {
        let listener = TcpListener::bind(("0.0.0.0", self.port)).map_err(|e| {
            TrainError::Distributed(format!(
                "NCCL rendezvous: cannot listen on port {} ({e}); is another job using it? Set \
                 GRASPMOLMO_NCCL_PORT",
                self.port
            ))
        })?;
        Ok(RendezvousServer {
            listener,
            timeout: self.timeout,
        })
    }

    /// Every other rank's side: connects (retrying until the timeout), says who it is, and
    /// reads the id.
    pub fn fetch(&self, rank: usize, world: usize) -> Result<[u8; ID_BYTES]> {
        let addr = self.address();
        let deadline = Instant::now() + self.timeout;
        let fail = |why: String| {
            TrainError::Distributed(format!(
                "rank {rank}: NCCL rendezvous with rank 0 at {addr} failed: {why}"
            ))
        };
        let mut last = String::from("no attempt");
        let mut stream = loop {
            let now = Instant::now();
            if now >= deadline {
                return Err(fail(format!(
                    "not reachable within {:.0} s ({last}); is rank 0 running, and is {addr} its \
                     address?",
                    self.timeout.as_secs_f64()
                )));
            }
            match connect_once(&addr, deadline - now) {
                Ok(s) => break s,
                Err(e) => last = e,
            }
            std::thread::sleep(Duration::from_millis(100));
        };
        let left = deadline
            .saturating_duration_since(Instant::now())
            .max(Duration::from_millis(1));
        let io = |e: std::io::Error| fail(e.to_string());
        stream.set_read_timeout(Some(left)).map_err(io)?;
        stream.set_write_timeout(Some(left)).map_err(io)?;
        let mut hello = Vec::with_capacity(24);
        hello.extend_from_slice(MAGIC);
        hello.extend_from_slice(&(rank as u64).to_le_bytes());
        hello.extend_from_slice(&(world as u64).to_le_bytes());
        stream.write_all(&hello).map_err(io)?;
        let mut reply = [0u8; 9 + ID_BYTES];
        stream.read_exact(&mut reply).map_err(|e| {
            fail(format!(
                "no id from rank 0 ({e}); does rank 0 expect this world size?"
            ))
        })?;
        if &reply[..8] != MAGIC {
            return Err(fail("the peer is not a graspmolmo-train rendezvous".into()));
        }
        if reply[8] != 1 {
            return Err(fail(format!(
                "rank 0 refused rank {rank} of {world} (it runs another world size, or this rank \
                 already connected)"
            )));
        }
        let mut id = [0u8; ID_BYTES];
        id.copy_from_slice(&reply[9..]);
        Ok(id)
    }
}

fn connect_once(addr: &str, timeout: Duration) -> std::result::Result<TcpStream, String> {
    let addrs: Vec<_> = addr
        .to_socket_addrs()
        .map_err(|e| format!("cannot resolve {addr}: {e}"))?
        .collect();
    let mut last = format!("{addr} resolves to no address");
    for a in addrs {
        match TcpStream::connect_timeout(&a, timeout.min(Duration::from_secs(5))) {
            Ok(s) => return Ok(s),
            Err(e) => last = e.to_string(),
        }
    }
    Err(last)
}

/// Rank 0's listening socket.
pub struct RendezvousServer {
    listener: TcpListener,
    timeout: Duration,
}

impl RendezvousServer {
    pub fn port(&self) -> Result<u16> {
        Ok(self
            .listener
            .local_addr()
            .map_err(|e| TrainError::Distributed(format!("NCCL rendezvous: {e}")))?
            .port())
    }

    /// Sends `id` to ranks `1..world`, each once; fails naming the ranks that did not come
    /// within the timeout.
    pub fn serve(&self, id: &[u8; ID_BYTES], world: usize) -> Result<()> {
        let port = self.port()?;
        let fail = |why: String| {
            TrainError::Distributed(format!("NCCL rendezvous on port {port} (rank 0): {why}"))
        };
        let io = |e: std::io::Error| fail(e.to_string());
        self.listener.set_nonblocking(true).map_err(io)?;
        let deadline = Instant::now() + self.timeout;
        let mut seen = BTreeSet::new();
        while seen.len() + 1 < world {
            let (mut stream, peer) = match self.listener.accept() {
                Ok(c) => c,
                Err(e) if e.kind() == ErrorKind::WouldBlock => {
                    if Instant::now() >= deadline {
                        let missing: Vec<String> = (1..world)
                            .filter(|r| !seen.contains(r))
                            .map(|r| r.to_string())
                            .collect();
                        return Err(fail(format!(
                            "rank(s) {} of {world} did not connect within {:.0} s",
                            missing.join(", "),
                            self.timeout.as_secs_f64()
                        )));
                    }
                    std::thread::sleep(Duration::from_millis(20));
                    continue;
                }
                Err(e) => return Err(io(e)),
            };
            // A peer that connects and says nothing must not stall the others for long.
            stream.set_nonblocking(false).map_err(io)?;
            stream
                .set_read_timeout(Some(Duration::from_secs(10)))
                .map_err(io)?;
            let mut hello = [0u8; 24];
            if stream.read_exact(&mut hello).is_err() || &hello[..8] != MAGIC {
                tracing::warn!(
                    "NCCL rendezvous: ignored a connection from {peer} that is not a rank"
                );
                continue;
            }
            let rank = u64::from_le_bytes(hello[8..16].try_into().unwrap_or_default()) as usize;
            let their_world =
                u64::from_le_bytes(hello[16..24].try_into().unwrap_or_default()) as usize;
            let ok = their_world == world && (1..world).contains(&rank) && !seen.contains(&rank);
            let mut reply = Vec::with_capacity(9 + ID_BYTES);
            reply.extend_from_slice(MAGIC);
            reply.push(ok as u8);
            reply.extend_from_slice(if ok { id } else { &[0u8; ID_BYTES] });
            // A write that fails means the peer went away: it retries or times out itself.
            let _ = stream.write_all(&reply);
            if !ok {
                return Err(fail(format!(
                    "{peer} says it is rank {rank} of {their_world}, but this job has {world} \
                     ranks{}",
                    if seen.contains(&rank) {
                        " and that rank already connected"
                    } else {
                        ""
                    }
                )));
            }
            seen.insert(rank);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dist::{detect, Launcher};

    fn local(port: u16, timeout_s: f64) -> Rendezvous {
        Rendezvous {
            host: "127.0.0.1".into(),
            port,
            timeout: Duration::from_secs_f64(timeout_s),
        }
    }

    #[test]
    fn every_rank_gets_rank_zeros_id() {
        let server = local(0, 20.0).listen().unwrap();
        let port = server.port().unwrap();
        let id: [u8; ID_BYTES] = std::array::from_fn(|i| (i * 7 % 251) as u8);
        let clients: Vec<_> = (1..4)
            .map(|r| std::thread::spawn(move || local(port, 20.0).fetch(r, 4)))
            .collect();
        server.serve(&id, 4).unwrap();
        for c in clients {
            assert_eq!(c.join().unwrap().unwrap(), id);
        }
    }

    #[test]
    fn a_missing_peer_or_server_is_an_error_naming_it() {
        let server = local(0, 0.5).listen().unwrap();
        let port = server.port().unwrap();
        let c = std::thread::spawn(move || local(port, 5.0).fetch(2, 3));
        let e = server.serve(&[1; ID_BYTES], 3).unwrap_err().to_string();
        assert!(e.contains("rank(s) 1 of 3 did not connect"), "{e}");
        assert!(c.join().unwrap().is_ok(), "rank 2 came and got the id");
        drop(server);
        let e = local(port, 0.5).fetch(1, 2).unwrap_err().to_string();
        assert!(e.contains(&format!("127.0.0.1:{port}")), "{e}");
        assert!(e.contains("not reachable"), "{e}");
    }

    #[test]
    fn a_rank_of_another_world_size_is_refused() {
        let server = local(0, 5.0).listen().unwrap();
        let port = server.port().unwrap();
        let c = std::thread::spawn(move || local(port, 5.0).fetch(1, 3));
        let e = server.serve(&[1; ID_BYTES], 2).unwrap_err().to_string();
        assert!(e.contains("rank 1 of 3"), "{e}");
        let e = c.join().unwrap().unwrap_err().to_string();
        assert!(e.contains("refused"), "{e}");
    }

    #[test]
    fn the_port_follows_torchrun_and_the_override() {
        let vars = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                pairs
                    .iter()
                    .find(|(n, _)| *n == k)
                    .map(|(_, v)| v.to_string())
            }
        };
        let torchrun: &[(&str, &str)] = &[
            ("RANK", "1"),
            ("WORLD_SIZE", "2"),
            ("MASTER_ADDR", "node7"),
            ("MASTER_PORT", "29500"),
        ];
        let launch = detect(vars(torchrun)).unwrap();
        assert_eq!(launch.launcher, Launcher::Torchrun);
        let r = Rendezvous::from_launch(&launch, vars(torchrun)).unwrap();
        assert_eq!(
            (r.address(), r.timeout.as_secs()),
            ("node7:29501".into(), 300)
        );
        let r = Rendezvous::from_launch(
            &launch,
            vars(&[
                ("GRASPMOLMO_NCCL_PORT", "4000"),
                ("GRASPMOLMO_NCCL_TIMEOUT", "2.5"),
            ]),
        )
        .unwrap();
        assert_eq!((r.port, r.timeout.as_secs_f64()), (4000, 2.5));
        let slurm: &[(&str, &str)] = &[
            ("SLURM_PROCID", "0"),
            ("SLURM_NTASKS", "2"),
            ("SLURM_NODELIST", "gpu[1-2]"),
        ];
        let r = Rendezvous::from_launch(&detect(vars(slurm)).unwrap(), vars(slurm)).unwrap();
        assert_eq!(r.address(), format!("gpu1:{DEFAULT_PORT}"));
        let mut bare = launch.clone();
        bare.master_addr = None;
        let e = Rendezvous::from_launch(&bare, vars(&[]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("MASTER_ADDR"), "{e}");
        let e = Rendezvous::from_launch(&launch, vars(&[("GRASPMOLMO_NCCL_TIMEOUT", "-1")]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("GRASPMOLMO_NCCL_TIMEOUT"), "{e}");
    }
}
