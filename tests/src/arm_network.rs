//! The arm's network as a test fixture (docs/testing.md, "Faults on the arm's network"): a
//! network namespace for the robot joined to this one by a veth pair, so that a fault can be put
//! on the link between the executor and franka-sim while a motion runs. The faults are a cut
//! (`ip link set down`), random loss of the arm's UDP stream (nftables `numgen`, both
//! directions) and congestion (a
//! `tbf` rate limit below the arm's 1 kHz traffic, whose queue delays packets up to its latency
//! and drops the rest). `tc netem` would give a plain delay, but the kernels of our machines are
//! built without it (`CONFIG_NET_SCH_NETEM` is not set), so congestion stands in for delay.
//! Needs root (or CAP_NET_ADMIN) and iproute2 + nftables; [`ArmNetwork::new`] says why not.

use std::process::Command;

/// A namespace `gm-arm-<pid>` holding the arm's end of a veth pair (address [`arm`](Self::arm)),
/// this namespace the other (address [`host`](Self::host)); removed, with the pair and its
/// rules, when dropped.
pub struct ArmNetwork {
    pub name: String,
    host_if: String,
    arm_if: String,
    subnet: u8,
}

/// Runs a command, its failure as a message.
fn run(args: &[&str]) -> Result<(), String> {
    let o = Command::new(args[0])
        .args(&args[1..])
        .output()
        .map_err(|e| format!("{}: {e}", args[0]))?;
    if o.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`{}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&o.stderr).trim()
        ))
    }
}

impl ArmNetwork {
    /// Makes the namespace and the link; `Err` says what is missing (not root, no iproute2 or
    /// nftables), for a SKIPPED line.
    pub fn new() -> Result<Self, String> {
        for tool in ["ip", "nft", "tc"] {
            if Command::new(tool).arg("-V").output().is_err() {
                return Err(format!("no `{tool}` (Debian: iproute2, nftables)"));
            }
        }
        remove_stale();
        let pid = std::process::id();
        let net = Self {
            name: format!("gm-arm-{pid}"),
            host_if: format!("gmh{}", pid % 100_000),
            arm_if: format!("gma{}", pid % 100_000),
            subnet: (pid % 200) as u8 + 20,
        };
        run(&["ip", "netns", "add", &net.name])?;
        let setup = || -> Result<(), String> {
            run(&[
                "ip",
                "link",
                "add",
                &net.host_if,
                "type",
                "veth",
                "peer",
                "name",
                &net.arm_if,
            ])?;
            run(&["ip", "link", "set", &net.arm_if, "netns", &net.name])?;
            run(&[
                "ip",
                "addr",
                "add",
                &format!("{}/24", net.host()),
                "dev",
                &net.host_if,
            ])?;
            run(&["ip", "link", "set", &net.host_if, "up"])?;
            net.exec(&["ip", "link", "set", "lo", "up"])?;
            net.exec(&[
                "ip",
                "addr",
                "add",
                &format!("{}/24", net.arm()),
                "dev",
                &net.arm_if,
            ])?;
            net.exec(&["ip", "link", "set", &net.arm_if, "up"])
        };
        setup()?;
        Ok(net)
    }

    /// The robot's address (inside the namespace).
    pub fn arm(&self) -> String {
        format!("10.213.{}.2", self.subnet)
    }

    /// This side's address.
    pub fn host(&self) -> String {
        format!("10.213.{}.1", self.subnet)
    }

    /// `args` run inside the namespace.
    pub fn exec(&self, args: &[&str]) -> Result<(), String> {
        let mut all = vec!["ip", "netns", "exec", &self.name];
        all.extend_from_slice(args);
        run(&all)
    }

    /// The prefix that runs a command inside the namespace.
    pub fn prefix(&self) -> Vec<String> {
        ["ip", "netns", "exec", &self.name]
            .iter()
            .map(|s| s.to_string())
            .collect()
    }

    /// The link goes down (a pulled cable).
    pub fn cut(&self) -> Result<(), String> {
        run(&["ip", "link", "set", &self.host_if, "down"])
    }

    /// Drops `percent` of the UDP packets both ways, at random: the arm's 1 kHz state and
    /// command stream. (The TCP command channel is left alone: a lost answer there waits for
    /// TCP's retransmission backoff, which at 40 % loss both ways once took longer than 90 s,
    /// and franka-rs, like libfranka, waits for the arm's answers without a deadline.)
    pub fn loss(&self, percent: u32) -> Result<(), String> {
        self.exec(&["nft", "add", "table", "inet", "fault"])?;
        for (chain, hook) in [("in", "input"), ("out", "output")] {
            self.exec(&[
                "nft",
                "add",
                "chain",
                "inet",
                "fault",
                chain,
                &format!("{{ type filter hook {hook} priority 0 ; }}"),
            ])?;
            self.exec(&[
                "nft",
                "add",
                "rule",
                "inet",
                "fault",
                chain,
                "meta",
                "l4proto",
                "udp",
                "numgen",
                "random",
                "mod",
                "100",
                "<",
                &percent.to_string(),
                "drop",
            ])?;
        }
        Ok(())
    }

    /// The robot's side sends at most `kbit` kbit/s; what exceeds it waits in a queue of up to
    /// `latency_ms` and is dropped past that.
    pub fn congest(&self, kbit: u32, latency_ms: u32) -> Result<(), String> {
        self.exec(&[
            "tc",
            "qdisc",
            "add",
            "dev",
            &self.arm_if,
            "root",
            "tbf",
            "rate",
            &format!("{kbit}kbit"),
            "burst",
            "1600",
            "latency",
            &format!("{latency_ms}ms"),
        ])
    }

    /// Every fault lifted: the link up, no loss, no rate limit.
    pub fn heal(&self) -> Result<(), String> {
        let _ = self.exec(&["nft", "delete", "table", "inet", "fault"]);
        let _ = self.exec(&["tc", "qdisc", "del", "dev", &self.arm_if, "root"]);
        run(&["ip", "link", "set", &self.host_if, "up"])
    }
}

/// The namespaces (and host ends) of test processes that died without removing them.
fn remove_stale() {
    let Ok(o) = Command::new("ip").args(["netns", "list"]).output() else {
        return;
    };
    for line in String::from_utf8_lossy(&o.stdout).lines() {
        let name = line.split_whitespace().next().unwrap_or("");
        let Some(pid) = name
            .strip_prefix("gm-arm-")
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if !std::path::Path::new(&format!("/proc/{pid}")).exists() {
            let _ = run(&["ip", "netns", "del", name]);
            let _ = run(&["ip", "link", "del", &format!("gmh{}", pid % 100_000)]);
        }
    }
}

impl Drop for ArmNetwork {
    fn drop(&mut self) {
        // Deleting the namespace deletes its end of the pair, and with it this end.
        let _ = run(&["ip", "netns", "del", &self.name]);
        let _ = run(&["ip", "link", "del", &self.host_if]);
    }
}
