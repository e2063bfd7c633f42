//! franka-sim as a test robot: a MuJoCo server speaking the FR3's network protocol (arm on TCP
//! 1337 + UDP, hand on 1338) on 127.0.0.1 (or in a network namespace of
//! [`crate::arm_network`]), from the venv `tests/franka-sim/setup.sh` builds.
//! One server at a time (the ports are fixed): [`FrankaSim::start`] holds a process-wide lock
//! until the server is dropped, which kills it.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard};

/// The venv: `GRASPMOLMO_FRANKA_SIM`, else the default of `tests/franka-sim/setup.sh`.
pub const ENV: &str = "GRASPMOLMO_FRANKA_SIM";

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// How the simulator is started.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// A virtual object this wide (m) between the fingers: grasps of it succeed.
    pub object_width: Option<f64>,
    /// Abort a motion on a broken joint position/velocity/acceleration/jerk limit, as the
    /// real robot does (the reflex tests need it).
    pub enforce_motion_limits: bool,
    /// Run the server inside this network namespace (see [`crate::arm_network`]), reached at
    /// `address`.
    pub netns: Option<String>,
    /// Where the server is reached (127.0.0.1, or its namespace's address).
    pub address: String,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            object_width: Some(0.03),
            enforce_motion_limits: true,
            netns: None,
            address: "127.0.0.1".into(),
        }
    }
}

/// A running franka-sim server.
pub struct FrankaSim {
    child: Option<Child>,
    /// The server's stdout and stderr.
    pub log: PathBuf,
    tmp: PathBuf,
    address: String,
    _lock: MutexGuard<'static, ()>,
}

/// The venv, or `None` (with a SKIPPED line) where none is installed. A venv named by the
/// environment but incomplete is a broken setup, not a skip.
pub fn venv() -> Option<PathBuf> {
    let (dir, named) = match std::env::var_os(ENV).filter(|v| !v.is_empty()) {
        Some(d) => (PathBuf::from(d), true),
        None => (
            PathBuf::from(std::env::var_os("HOME").unwrap_or_default())
                .join(".cache/graspmolmo/franka-sim-1.1.7"),
            false,
        ),
    };
    let ok = dir.join("bin/run-franka-sim-server").is_file() && dir.join("fr3.xml").is_file();
    match (ok, named) {
        (true, _) => Some(dir),
        (false, true) => panic!(
            "{ENV}={} has no bin/run-franka-sim-server or fr3.xml: run tests/franka-sim/setup.sh",
            dir.display()
        ),
        (false, false) => {
            eprintln!(
                "SKIPPED: no franka-sim (run `export {ENV}=$(bash tests/franka-sim/setup.sh | tail -n1)`)"
            );
            None
        }
    }
}

fn port_open(address: &str, port: u16) -> bool {
    let Ok(ip) = address.parse::<std::net::IpAddr>() else {
        return false;
    };
    std::net::TcpStream::connect_timeout(&(ip, port).into(), std::time::Duration::from_millis(200))
        .is_ok()
}

impl FrankaSim {
    /// Starts a server and waits until it streams states (`franka-sim-check`); `None` when
    /// franka-sim is not installed.
    pub fn start(options: &SimOptions) -> Option<Self> {
        let venv = venv()?;
        let lock = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
        assert!(
            !port_open(&options.address, 1337),
            "{}:1337 is taken: another robot server is running",
            options.address
        );
        let dir = std::env::temp_dir().join(format!(
            "franka-sim-{}-{}",
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos())
        ));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let log = dir.join("server.log");
        let out = std::fs::File::create(&log).expect("server log");
        // Ahead of everything else on the machine, as a robot's controller is: every 1 kHz cycle
        // the server misses it extrapolates, and the command after is judged against the guess.
        // (`nice` runs the server at normal priority where raising it is not allowed.)
        let mut cmd = match &options.netns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns, "nice"]);
                c
            }
            None => Command::new("nice"),
        };
        cmd.args(["-n", "-10"])
            .arg(venv.join("bin/run-franka-sim-server"))
            .args(["--physics", "mujoco"])
            .env("FR3_MJCF", venv.join("fr3.xml"))
            .stdin(Stdio::null())
            .stdout(out.try_clone().expect("log handle"))
            .stderr(out);
        if options.enforce_motion_limits {
            cmd.arg("--enforce-motion-limits");
        }
        if let Some(w) = options.object_width {
            cmd.arg("--gripper-object-width").arg(w.to_string());
        }
        let child = cmd.spawn().expect("starting run-franka-sim-server");
        let mut sim = Self {
            child: Some(child),
            log,
            tmp: dir,
            address: options.address.clone(),
            _lock: lock,
        };
        let check = Command::new(venv.join("bin/franka-sim-check"))
            .args([
                "--host",
                &options.address,
                "--port",
                "1337",
                "--timeout",
                "120",
            ])
            .output()
            .expect("running franka-sim-check");
        if !check.status.success() {
            sim.stop();
            panic!(
                "franka-sim did not come up: {}{}\n--- server log ---\n{}",
                String::from_utf8_lossy(&check.stdout),
                String::from_utf8_lossy(&check.stderr),
                sim.log_text()
            );
        }
        Some(sim)
    }

    /// Kills the server (a robot that vanished mid-motion, for the communication tests).
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// What the server printed so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// How often `needle` occurs in the server's log so far.
    pub fn log_count(&self, needle: &str) -> usize {
        self.log_text().matches(needle).count()
    }

    /// Waits (up to `timeout`) until `needle` occurs at least `count` times in the server's log
    /// (a motion of the client under test rather than an earlier one, e.g. `robot home`'s).
    pub fn wait_for_log_count(
        &self,
        needle: &str,
        count: usize,
        timeout: std::time::Duration,
    ) -> bool {
        let t = std::time::Instant::now();
        while t.elapsed() < timeout {
            if self.log_count(needle) >= count {
                return true;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        false
    }

    /// The server's log folder (kept until drop).
    pub fn dir(&self) -> &Path {
        &self.tmp
    }
}

impl Drop for FrankaSim {
    fn drop(&mut self) {
        self.stop();
        // Let the ports close before the next server binds them.
        let t = std::time::Instant::now();
        while (port_open(&self.address, 1337) || port_open(&self.address, 1338))
            && t.elapsed().as_secs() < 10
        {
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = std::fs::remove_dir_all(&self.tmp);
    }
}
