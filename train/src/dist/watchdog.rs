//! A bounded end for a job that lost a rank (docs/training.md, "When a rank dies or freezes"):
//! a killed rank is noticed by the launcher (`mpirun`, torchrun), but a frozen one (stopped,
//! swapped out, a hung node) leaves the others blocked inside a collective for ever. Every rank
//! of a job of several therefore writes a heartbeat, `<run>/.ranks/rank-<r>.json` (its PID,
//! host, step and the collective it is in), from a thread of its own every `timeout / 10`; each
//! rank reads the others'. A heartbeat of this job older than the timeout means that rank is
//! frozen or gone: the rank that sees it says which rank, where it was and for how long, and
//! exits with [`EXIT_RANK_LOST`], which makes the launcher end the whole job.
//!
//! A heartbeat that is missing (another node without a shared run folder) is never taken for
//! a lost rank; one of an earlier job on the folder is told apart by a token rank 0 broadcasts.
//! The timeout is `GRASPMOLMO_DIST_TIMEOUT` seconds ([`DEFAULT_TIMEOUT_S`]; `0` turns the
//! watchdog off).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use serde::{Deserialize, Serialize};

use super::Collective;
use crate::{Result, TrainError};

/// Seconds without a heartbeat after which a rank counts as frozen or gone.
pub const DEFAULT_TIMEOUT_S: f64 = 300.0;
/// The exit status of a rank that ends the job because another one was lost.
pub const EXIT_RANK_LOST: i32 = 75;
/// The folder of the heartbeats, inside the run folder.
pub const HEARTBEAT_DIR: &str = ".ranks";

/// The timeout `GRASPMOLMO_DIST_TIMEOUT` gives (`get` is `std::env::var` outside tests):
/// `None` when it is `0` (off).
pub fn timeout_from_env(get: impl Fn(&str) -> Option<String>) -> Result<Option<Duration>> {
    let s = super::seconds_var(
        get,
        "GRASPMOLMO_DIST_TIMEOUT",
        Some("turns the watchdog off"),
    )?
    .unwrap_or(DEFAULT_TIMEOUT_S);
    Ok((s > 0.0).then(|| Duration::from_secs_f64(s)))
}

/// One rank's heartbeat file.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Heartbeat {
    /// The job's token (rank 0's, broadcast at the start).
    pub job: String,
    pub rank: usize,
    pub pid: u32,
    pub host: String,
    /// The optimizer step the rank is on.
    pub step: u64,
    /// Collectives the rank has entered.
    pub collectives: u64,
    /// The collective it is in now, if any, and for how many seconds.
    pub waiting_in: Option<String>,
    pub waiting_s: f64,
}

#[derive(Default)]
struct Progress {
    step: AtomicU64,
    collectives: AtomicU64,
    waiting: Mutex<Option<(&'static str, Instant)>>,
}

/// A [`Collective`] with the heartbeat and the watch on the other ranks.
pub struct Watched {
    inner: Box<dyn Collective>,
    progress: Arc<Progress>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    file: PathBuf,
}

/// What the watch found wrong: the message the job ends with.
#[derive(Debug, Clone, PartialEq)]
pub struct Lost {
    pub rank: usize,
    pub message: String,
}

/// The first rank of `world` whose heartbeat in `dir` belongs to `job` and is older than
/// `timeout` at `now` (files of other jobs and missing files are skipped).
pub fn lost_rank(
    dir: &Path,
    job: &str,
    me: usize,
    world: usize,
    timeout: Duration,
    now: SystemTime,
) -> Option<Lost> {
    (0..world).filter(|&r| r != me).find_map(|r| {
        let path = dir.join(format!("rank-{r}.json"));
        let modified = std::fs::metadata(&path).ok()?.modified().ok()?;
        let beat: Heartbeat = serde_json::from_slice(&std::fs::read(&path).ok()?).ok()?;
        if beat.job != job {
            return None;
        }
        let age = now.duration_since(modified).unwrap_or_default();
        (age > timeout).then(|| Lost {
            rank: r,
            message: format!(
                "rank {r} (pid {} on {}) has sent no heartbeat for {:.1} s (limit {:.1} s, \
                 GRASPMOLMO_DIST_TIMEOUT): it is frozen or gone. It was at step {}{}; ending the \
                 job (rank {me} of {world} exits {EXIT_RANK_LOST})",
                beat.pid,
                beat.host,
                age.as_secs_f64(),
                timeout.as_secs_f64(),
                beat.step,
                beat.waiting_in
                    .as_deref()
                    .map(|op| format!(", waiting {:.1} s in {op}", beat.waiting_s))
                    .unwrap_or_default(),
            ),
        })
    })
}

impl Watched {
    /// Wraps `inner` (a collective call on every rank: rank 0's job token is broadcast) and
    /// starts the heartbeat in `run_dir/.ranks`. `on_lost` runs when another rank is lost (the
    /// command exits there; tests record it).
    pub fn new(
        inner: Box<dyn Collective>,
        run_dir: &Path,
        timeout: Duration,
        on_lost: impl Fn(Lost) + Send + 'static,
    ) -> Result<Self> {
        let mut token = if inner.rank() == 0 {
            format!(
                "{}-{}-{}",
                graspmolmo_data::lock::host_name(),
                std::process::id(),
                SystemTime::now()
                    .duration_since(SystemTime::UNIX_EPOCH)
                    .unwrap_or_default()
                    .as_nanos()
            )
            .into_bytes()
        } else {
            Vec::new()
        };
        inner.broadcast_bytes(&mut token, 0)?;
        let job = String::from_utf8_lossy(&token).into_owned();
        let dir = run_dir.join(HEARTBEAT_DIR);
        std::fs::create_dir_all(&dir)
            .map_err(|e| TrainError::Distributed(format!("cannot make {}: {e}", dir.display())))?;
        let (rank, world) = (inner.rank(), inner.world_size());
        let file = dir.join(format!("rank-{rank}.json"));
        let progress = Arc::new(Progress::default());
        let stop = Arc::new(AtomicBool::new(false));
        let host = graspmolmo_data::lock::host_name();
        let beat = {
            let (progress, file, job) = (progress.clone(), file.clone(), job.clone());
            move || {
                let waiting = *progress.waiting.lock().unwrap_or_else(|e| e.into_inner());
                let h = Heartbeat {
                    job: job.clone(),
                    rank,
                    pid: std::process::id(),
                    host: host.clone(),
                    step: progress.step.load(Ordering::Relaxed),
                    collectives: progress.collectives.load(Ordering::Relaxed),
                    waiting_in: waiting.map(|(op, _)| op.to_string()),
                    waiting_s: waiting.map_or(0.0, |(_, t)| t.elapsed().as_secs_f64()),
                };
                if let Ok(bytes) = serde_json::to_vec(&h) {
                    if let Err(e) = graspmolmo_data::fsutil::write_atomic(&file, &bytes) {
                        tracing::warn!("heartbeat {}: {e}", file.display());
                    }
                }
            }
        };
        beat();
        let interval = (timeout / 10).clamp(Duration::from_millis(100), Duration::from_secs(5));
        let thread = {
            let stop = stop.clone();
            std::thread::Builder::new()
                .name("rank-watchdog".into())
                .spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        std::thread::sleep(interval);
                        beat();
                        if let Some(lost) =
                            lost_rank(&dir, &job, rank, world, timeout, SystemTime::now())
                        {
                            on_lost(lost);
                            return;
                        }
                    }
                })
                .map_err(|e| TrainError::Distributed(format!("cannot start the watchdog: {e}")))?
        };
        Ok(Self {
            inner,
            progress,
            stop,
            thread: Some(thread),
            file,
        })
    }

    fn during<T>(&self, op: &'static str, f: impl FnOnce(&dyn Collective) -> T) -> T {
        self.progress.collectives.fetch_add(1, Ordering::Relaxed);
        *self
            .progress
            .waiting
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = Some((op, Instant::now()));
        let out = f(self.inner.as_ref());
        *self
            .progress
            .waiting
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = None;
        out
    }
}

impl Drop for Watched {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.file);
        // The folder goes with the last rank's file (a no-op while others remain).
        if let Some(dir) = self.file.parent() {
            let _ = std::fs::remove_dir(dir);
        }
    }
}

impl Collective for Watched {
    fn rank(&self) -> usize {
        self.inner.rank()
    }
    fn world_size(&self) -> usize {
        self.inner.world_size()
    }
    fn all_reduce_f32(&self, buf: &mut [f32]) -> Result<()> {
        self.during("all-reduce", |c| c.all_reduce_f32(buf))
    }
    fn all_reduce_f64(&self, buf: &mut [f64]) -> Result<()> {
        self.during("all-reduce", |c| c.all_reduce_f64(buf))
    }
    fn reduce_scatter_f32(&self, input: &[f32], output: &mut [f32]) -> Result<()> {
        self.during("reduce-scatter", |c| c.reduce_scatter_f32(input, output))
    }
    fn all_gather_f32(&self, input: &[f32], output: &mut [f32]) -> Result<()> {
        self.during("all-gather", |c| c.all_gather_f32(input, output))
    }
    fn broadcast_bytes(&self, buf: &mut Vec<u8>, root: usize) -> Result<()> {
        self.during("broadcast", |c| c.broadcast_bytes(buf, root))
    }
    fn barrier(&self) -> Result<()> {
        self.during("barrier", |c| c.barrier())
    }
    fn backend(&self) -> &'static str {
        self.inner.backend()
    }
    fn set_step(&self, step: u64) {
        self.progress.step.store(step, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, beat: &Heartbeat) {
        std::fs::write(
            dir.join(format!("rank-{}.json", beat.rank)),
            serde_json::to_vec(beat).unwrap(),
        )
        .unwrap();
    }

    fn beat(job: &str, rank: usize) -> Heartbeat {
        Heartbeat {
            job: job.into(),
            rank,
            pid: 4242,
            host: "node7".into(),
            step: 12,
            collectives: 80,
            waiting_in: Some("all-reduce".into()),
            waiting_s: 1.5,
        }
    }

    #[test]
    fn a_stale_heartbeat_of_this_job_names_the_rank_and_where_it_was() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        write(d, &beat("job-a", 1));
        write(d, &beat("job-a", 2));
        let t = Duration::from_secs(5);
        let now = SystemTime::now();
        assert_eq!(lost_rank(d, "job-a", 0, 3, t, now), None, "fresh beats");
        let later = now + Duration::from_secs(6);
        let lost = lost_rank(d, "job-a", 0, 3, t, later).expect("rank 1 is stale");
        assert_eq!(lost.rank, 1);
        for part in [
            "rank 1 (pid 4242 on node7)",
            "frozen or gone",
            "step 12",
            "in all-reduce",
        ] {
            assert!(lost.message.contains(part), "{part}: {}", lost.message);
        }
        // The rank itself is never its own lost peer.
        assert_eq!(lost_rank(d, "job-a", 1, 2, t, later).map(|l| l.rank), None);
    }

    #[test]
    fn other_jobs_and_missing_heartbeats_are_not_lost_ranks() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        write(d, &beat("an-earlier-job", 1));
        let later = SystemTime::now() + Duration::from_secs(3600);
        // rank 1's file is another job's, rank 2 has none (another node): nothing is lost.
        assert_eq!(
            lost_rank(d, "job-b", 0, 3, Duration::from_secs(5), later),
            None
        );
    }

    #[test]
    fn the_timeout_comes_from_the_environment() {
        let env = |v: &'static str| {
            move |k: &str| (k == "GRASPMOLMO_DIST_TIMEOUT").then(|| v.to_string())
        };
        assert_eq!(
            timeout_from_env(|_| None).unwrap(),
            Some(Duration::from_secs_f64(DEFAULT_TIMEOUT_S))
        );
        assert_eq!(
            timeout_from_env(env("2.5")).unwrap(),
            Some(Duration::from_millis(2500))
        );
        assert_eq!(timeout_from_env(env("0")).unwrap(), None);
        let e = timeout_from_env(env("soon")).unwrap_err();
        assert!(e.to_string().contains("GRASPMOLMO_DIST_TIMEOUT"), "{e}");
    }

    #[test]
    fn a_peer_that_stops_beating_is_reported_by_the_watchdog_thread() {
        // Two ranks in one folder: rank 1 is a file that never beats again.
        let dir = tempfile::tempdir().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        struct Two;
        impl Collective for Two {
            fn rank(&self) -> usize {
                0
            }
            fn world_size(&self) -> usize {
                2
            }
            fn all_reduce_f32(&self, _: &mut [f32]) -> Result<()> {
                Ok(())
            }
            fn all_reduce_f64(&self, _: &mut [f64]) -> Result<()> {
                Ok(())
            }
            fn reduce_scatter_f32(&self, _: &[f32], _: &mut [f32]) -> Result<()> {
                Ok(())
            }
            fn all_gather_f32(&self, _: &[f32], _: &mut [f32]) -> Result<()> {
                Ok(())
            }
            fn broadcast_bytes(&self, _: &mut Vec<u8>, _: usize) -> Result<()> {
                Ok(())
            }
            fn barrier(&self) -> Result<()> {
                Ok(())
            }
            fn backend(&self) -> &'static str {
                "test"
            }
        }
        let w = Watched::new(
            Box::new(Two),
            dir.path(),
            Duration::from_millis(400),
            move |l| {
                let _ = tx.send(l);
            },
        )
        .unwrap();
        let mine: Heartbeat = serde_json::from_slice(
            &std::fs::read(dir.path().join(HEARTBEAT_DIR).join("rank-0.json")).unwrap(),
        )
        .unwrap();
        let mut peer = beat(&mine.job, 1);
        peer.waiting_in = None;
        write(&dir.path().join(HEARTBEAT_DIR), &peer);
        let started = Instant::now();
        let lost = rx
            .recv_timeout(Duration::from_secs(10))
            .expect("the watchdog fired");
        assert_eq!(lost.rank, 1);
        assert!(started.elapsed() >= Duration::from_millis(400));
        drop(w);
        assert!(
            !dir.path().join(HEARTBEAT_DIR).join("rank-0.json").exists(),
            "a clean end removes the rank's heartbeat"
        );
    }
}
