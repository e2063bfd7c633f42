//! `graspmolmo serve` against the pointer fixture model on the sample scene: its answers equal
//! `graspmolmo predict --json` field by field (timings aside) for one task and two, and
//! `predict --server` prints the same; under 32 concurrent clients every answer is right or a 503
//! and `/metrics` counts them; every error case has its status (400 naming the field, 401, 413,
//! 501, 503, 504), a disconnected client frees its slot, and SIGTERM drains before exit 0.

use std::collections::BTreeMap;
use std::io::Write;
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use graspmolmo_infer::api::{Base64, PredictRequest};
use graspmolmo_infer::client::{Client, ClientError};
use graspmolmo_tests::{
    fixture, sample_scene as scene, sample_scene_depth_args, sample_scene_frame_args,
};
use serde_json::Value;

use crate::bin;

/// A running `graspmolmo serve` on a free loopback port, killed when dropped.
struct Serve {
    child: Child,
    addr: String,
    _dir: tempfile::TempDir,
}

impl Serve {
    fn start(extra: &[&str]) -> Serve {
        let dir = tempfile::tempdir().unwrap();
        let addr_file = dir.path().join("addr");
        let child = bin()
            .args(["serve", "--port", "0", "--model"])
            .arg(fixture("molmo-tiny-pointer"))
            .arg("--address-file")
            .arg(&addr_file)
            .args(extra)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let t = Instant::now();
        let addr = loop {
            if let Ok(a) = std::fs::read_to_string(&addr_file) {
                break a;
            }
            assert!(t.elapsed() < Duration::from_secs(60), "serve did not bind");
            std::thread::sleep(Duration::from_millis(20));
        };
        let s = Serve {
            child,
            addr,
            _dir: dir,
        };
        let c = s.client(None);
        while !c.ready().unwrap_or(false) {
            assert!(
                t.elapsed() < Duration::from_secs(120),
                "serve never got ready"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        s
    }

    fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    fn client(&self, token: Option<&str>) -> Client {
        Client::new(
            &self.url(),
            token.map(str::to_string),
            Duration::from_secs(120),
        )
        .unwrap()
    }

    fn metrics(&self) -> String {
        ureq::get(&format!("{}/metrics", self.url()))
            .call()
            .unwrap()
            .into_string()
            .unwrap()
    }

    /// The value of one sample line (`name{labels}`), 0 when absent.
    fn metric(&self, sample: &str) -> f64 {
        metric_in(&self.metrics(), sample)
    }

    /// Waits until `sample` reaches `value`.
    fn wait_metric(&self, sample: &str, value: f64) {
        self.wait_metric_until(sample, &format!("= {value}"), |v| v == value);
    }

    /// Waits until `sample`'s value passes `ok` (`what` says how, for the failure message).
    fn wait_metric_until(&self, sample: &str, what: &str, ok: impl Fn(f64) -> bool) {
        let t = Instant::now();
        loop {
            let text = self.metrics();
            if ok(metric_in(&text, sample)) {
                return;
            }
            assert!(
                t.elapsed() < Duration::from_secs(60),
                "{sample} never became {what}:\n{text}"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn metric_in(text: &str, sample: &str) -> f64 {
    text.lines()
        .find_map(|l| {
            l.strip_prefix(sample)?
                .strip_prefix(' ')?
                .trim()
                .parse()
                .ok()
        })
        .unwrap_or(0.0)
}

fn read(name: &str) -> Vec<u8> {
    std::fs::read(scene(name)).unwrap()
}

/// The sample scene with its stored grasps, as a request.
fn request(tasks: &[&str]) -> PredictRequest {
    PredictRequest::with_candidates(
        read("rgb.png"),
        read("depth.png"),
        serde_json::from_slice(&read("intrinsics.json")).unwrap(),
        tasks.iter().map(|t| t.to_string()).collect(),
        read("grasps.npy"),
    )
}

fn scene_args(c: &mut Command, tasks: &[&str]) {
    c.args(sample_scene_frame_args())
        .arg("--grasps")
        .arg(scene("grasps.npy"))
        .arg("--json");
    for t in tasks {
        c.args(["--task", t]);
    }
}

/// `graspmolmo predict --json` in-process (the model loaded here), as a list of predictions.
fn predict_local(tasks: &[&str]) -> Vec<Value> {
    let mut c = bin();
    c.args(["predict", "--model"])
        .arg(fixture("molmo-tiny-pointer"));
    scene_args(&mut c, tasks);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    as_list(serde_json::from_slice(&o.stdout).unwrap())
}

fn as_list(v: Value) -> Vec<Value> {
    match v {
        Value::Array(a) => a,
        o => vec![o],
    }
}

/// A prediction without its measured timings.
fn untimed(mut v: Value) -> Value {
    let t = v
        .as_object_mut()
        .unwrap()
        .remove("timings")
        .expect("timings");
    for k in ["vision_ms", "prefill_ms", "decode_ms", "match_ms"] {
        assert!(t[k].as_f64().is_some_and(|x| x >= 0.0), "{k} in {t}");
    }
    v
}

/// Every field but timings equal, and at least one chosen grasp (the test would be empty otherwise).
fn assert_same(served: &[Value], local: &[Value]) {
    assert_eq!(served.len(), local.len());
    for (s, l) in served.iter().zip(local) {
        assert_eq!(untimed(s.clone()), untimed(l.clone()));
    }
    assert!(local.iter().any(|p| p["outcome"]["status"] == "chosen"));
}

fn served(c: &Client, tasks: &[&str]) -> Vec<Value> {
    c.predict(&request(tasks))
        .unwrap()
        .into_iter()
        .map(|p| serde_json::to_value(p).unwrap())
        .collect()
}

/// A raw POST: status, headers and body (for the cases a well-behaved client never sends).
fn post_raw(addr: &str, path: &str, body: &[u8], headers: &[(&str, &str)]) -> (u16, String, Value) {
    let mut req = ureq::post(&format!("http://{addr}{path}"));
    for (k, v) in headers {
        req = req.set(k, v);
    }
    let (status, resp) = match req.send_bytes(body) {
        Ok(r) => (r.status(), r),
        Err(ureq::Error::Status(s, r)) => (s, r),
        Err(e) => panic!("{path}: {e}"),
    };
    let retry = resp.header("Retry-After").unwrap_or("").to_string();
    let text = resp.into_string().unwrap();
    (
        status,
        retry,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

const TASKS: [&str; 4] = [
    "pour me some tea",
    "hand me the knife",
    "open the bottle",
    "put the mug away",
];

#[test]
fn served_predictions_equal_predict_json_for_one_task_and_two() {
    let s = Serve::start(&["--no-proposer"]);
    let c = s.client(None);
    let local = predict_local(&TASKS[..2]);
    let first = served(&c, &TASKS[..1]);
    assert_eq!(first[0]["timings"]["prefix_cached"], false, "{}", first[0]);
    assert_same(&first, &local[..1]);
    // The same frame again: its prefix comes from the worker's cache, the answers are the same.
    let second = served(&c, &TASKS[..2]);
    for p in &second {
        assert_eq!(p["timings"]["prefix_cached"], true, "{p}");
        assert_eq!(p["timings"]["vision_ms"], 0.0, "{p}");
    }
    assert_same(&second, &local);
    let text = s.metrics();
    assert_eq!(
        metric_in(
            &text,
            "graspmolmo_prefix_cache_lookups_total{outcome=\"hit\"}"
        ),
        1.0
    );
    assert!(
        metric_in(&text, "graspmolmo_prefix_cache_bytes") > 0.0,
        "{text}"
    );
    // The response is the CLI's shape: an object for one task, a list for two.
    let (status, _, one) = post_raw(
        &s.addr,
        "/v1/predict",
        &serde_json::to_vec(&request(&TASKS[..1])).unwrap(),
        &[],
    );
    assert_eq!(status, 200);
    assert!(
        one.is_object() && one["timings"]["queue_ms"].is_number(),
        "{one}"
    );
    // `predict --server` prints what `predict` prints.
    let mut cmd = bin();
    cmd.args(["predict", "--server"]).arg(s.url());
    scene_args(&mut cmd, &TASKS[..2]);
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_same(&as_list(serde_json::from_slice(&o.stdout).unwrap()), &local);
    // /v1/model describes what was loaded: `--dtype auto` (the default) resolved for this CPU.
    let m = c.model().unwrap();
    assert_eq!(m["dtype"], graspmolmo_model::WeightFormat::auto().0.name());
    assert_eq!(m["device"], "cpu");
    assert!(m["parameters"].as_u64().unwrap() > 1000, "{m}");
    // With speculative decoding the answers are the same, with drafts from earlier answers too.
    let spec = Serve::start(&["--no-proposer", "--speculative", "--prefix-cache", "0"]);
    let c = spec.client(None);
    for _ in 0..2 {
        let answers = served(&c, &TASKS[..2]);
        assert!(answers
            .iter()
            .all(|p| p["timings"]["prefix_cached"] == false));
        assert_same(&answers, &local);
    }
}

fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap()
}

#[test]
fn under_load_every_answer_is_right_or_busy_and_metrics_count_them() {
    let s = Serve::start(&["--no-proposer", "--max-queue", "4"]);
    let expected: BTreeMap<String, Value> = predict_local(&TASKS)
        .into_iter()
        .map(|p| (p["task"].as_str().unwrap().to_string(), untimed(p)))
        .collect();
    let c = s.client(None);
    // Warm up (allocator pools, the first image's caches), then take the idle footprint.
    for t in TASKS {
        assert_eq!(untimed(served(&c, &[t]).remove(0)), expected[t]);
    }
    std::thread::sleep(Duration::from_secs(2));
    let idle = rss_kib(s.pid());
    let (clients, per_client) = (32, 10);
    let results: Vec<(usize, usize)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..clients)
            .map(|i| {
                let c = c.clone();
                let expected = &expected;
                scope.spawn(move || {
                    let (mut ok, mut busy) = (0, 0);
                    for j in 0..per_client {
                        let task = TASKS[(i + j) % TASKS.len()];
                        match c.predict(&request(&[task])) {
                            Ok(mut p) => {
                                assert_eq!(p.len(), 1);
                                let got = untimed(serde_json::to_value(p.remove(0)).unwrap());
                                assert_eq!(&got, &expected[task], "client {i} request {j}");
                                ok += 1;
                            }
                            Err(ClientError::Busy { retry_after_s, .. }) => {
                                assert!(retry_after_s.is_some_and(|s| s >= 1));
                                busy += 1;
                                std::thread::sleep(Duration::from_millis(10));
                            }
                            Err(e) => panic!("client {i} request {j}: {e}"),
                        }
                    }
                    (ok, busy)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let ok: usize = results.iter().map(|r| r.0).sum();
    let busy: usize = results.iter().map(|r| r.1).sum();
    assert_eq!(ok + busy, clients * per_client);
    assert!(ok >= 5 && busy > 0, "{ok} answered, {busy} busy");
    eprintln!("load: {ok} answered, {busy} busy (503)");
    let text = s.metrics();
    let warm = TASKS.len() as f64;
    assert_eq!(
        metric_in(
            &text,
            r#"graspmolmo_requests_total{endpoint="/v1/predict",status="200"}"#
        ),
        ok as f64 + warm,
        "{text}"
    );
    assert_eq!(
        metric_in(
            &text,
            r#"graspmolmo_requests_total{endpoint="/v1/predict",status="503"}"#
        ),
        busy as f64,
        "{text}"
    );
    assert_eq!(metric_in(&text, "graspmolmo_queue_depth"), 0.0, "{text}");
    // Back to the idle footprint once the bodies and decoded frames are freed.
    let t = Instant::now();
    let mut now = rss_kib(s.pid());
    while now > idle + idle / 10 + 16 * 1024 && t.elapsed() < Duration::from_secs(20) {
        // A monitoring probe meanwhile, as in production.
        assert!(c.ready().unwrap());
        std::thread::sleep(Duration::from_millis(250));
        now = rss_kib(s.pid());
    }
    eprintln!("RSS idle {idle} KiB, after the load {now} KiB");
    assert!(
        now <= idle + idle / 10 + 16 * 1024,
        "RSS {now} KiB after the load, {idle} KiB idle"
    );
}

/// The field a 400 names for a body.
fn bad_field(addr: &str, body: &Value) -> (u16, String) {
    let (status, _, v) = post_raw(addr, "/v1/predict", &serde_json::to_vec(body).unwrap(), &[]);
    (
        status,
        v["error"]["field"].as_str().unwrap_or("").to_string(),
    )
}

#[test]
fn malformed_requests_are_400_naming_the_field() {
    let s = Serve::start(&["--no-proposer"]);
    let good = serde_json::to_value(request(&TASKS[..1])).unwrap();
    for field in ["rgb", "depth", "intrinsics", "tasks"] {
        let mut b = good.clone();
        b.as_object_mut().unwrap().remove(field);
        assert_eq!(
            bad_field(&s.addr, &b),
            (400, field.to_string()),
            "without {field}"
        );
    }
    let mut b = good.clone();
    b.as_object_mut().unwrap().remove("candidates");
    assert_eq!(bad_field(&s.addr, &b), (400, "candidates".into()));
    let cases: Vec<(&str, Value, &str)> = vec![
        ("rgb", Value::from("not base64!"), "rgb"),
        ("rgb", Value::from("aGVsbG8="), "rgb"),
        ("depth", Value::from("aGVsbG8="), "depth"),
        ("tasks", Value::from("one task"), "tasks"),
        ("tasks", serde_json::json!([]), "tasks"),
        ("tasks", serde_json::json!(["ok", "  "]), "tasks[1]"),
        ("intrinsics", serde_json::json!({"fx": 1}), "intrinsics"),
        ("candidates", Value::from("aGVsbG8="), "candidates"),
        ("template", Value::from("other"), "template"),
        ("max_new_tokens", Value::from(0), "max_new_tokens"),
        ("unknown_field", Value::from(1), "unknown_field"),
    ];
    for (key, value, field) in cases {
        let mut b = good.clone();
        b[key] = value.clone();
        assert_eq!(
            bad_field(&s.addr, &b),
            (400, field.to_string()),
            "{key} = {value}"
        );
    }
    let (status, _, v) = post_raw(&s.addr, "/v1/predict", b"{not json", &[]);
    assert_eq!(
        (status, v["error"]["field"].as_str()),
        (400, Some("body")),
        "{v}"
    );
    // Proposing without a proposer is the server's limit, not the request's fault.
    let mut b = good.clone();
    b.as_object_mut().unwrap().remove("candidates");
    b["propose"] = Value::from(true);
    let (status, _, v) = post_raw(
        &s.addr,
        "/v1/predict",
        &serde_json::to_vec(&b).unwrap(),
        &[],
    );
    assert_eq!(status, 501, "{v}");
    // None of it reached the model.
    assert_eq!(
        s.metric(r#"graspmolmo_stage_duration_seconds_count{stage="queue"}"#),
        0.0
    );
}

#[test]
fn a_token_file_requires_the_bearer_token_and_bodies_are_limited() {
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, "s3cret\n").unwrap();
    let s = Serve::start(&[
        "--no-proposer",
        "--token-file",
        token.to_str().unwrap(),
        "--max-body",
        "256KiB",
    ]);
    let body = serde_json::to_vec(&request(&TASKS[..1])).unwrap();
    assert!(body.len() < 256 * 1024, "{} bytes", body.len());
    let (status, _, v) = post_raw(&s.addr, "/v1/predict", &body, &[]);
    assert_eq!(status, 401, "{v}");
    let (status, _, _) = post_raw(
        &s.addr,
        "/v1/predict",
        &body,
        &[("Authorization", "Bearer wrong")],
    );
    assert_eq!(status, 401);
    assert!(matches!(
        s.client(Some("wrong")).model(),
        Err(ClientError::Unauthorized { .. })
    ));
    // /healthz stays open for probes; everything else answers with the token.
    assert!(s.client(None).ready().unwrap());
    let c = s.client(Some("s3cret"));
    assert_eq!(served(&c, &TASKS[..1]).len(), 1);
    let (status, _, v) = post_raw(
        &s.addr,
        "/v1/predict",
        &vec![b' '; 300 * 1024],
        &[("Authorization", "Bearer s3cret")],
    );
    assert_eq!(status, 413, "{v}");
    assert_eq!(v["error"]["field"], "body");
}

/// Sends a request on a thread; its answer comes back on the handle.
fn spawn_predict(
    c: &Client,
    tasks: &'static [&'static str],
) -> std::thread::JoinHandle<Result<Vec<graspmolmo_infer::Prediction>, ClientError>> {
    let c = c.clone();
    std::thread::spawn(move || c.predict(&request(tasks)))
}

/// Eight tasks: long enough for the other requests of a test to queue behind it.
const LONG: [&str; 8] = [
    "pour me some tea",
    "hand me the knife",
    "open the bottle",
    "put the mug away",
    "pour me some tea",
    "hand me the knife",
    "open the bottle",
    "put the mug away",
];

#[test]
fn a_full_queue_is_503_and_a_disconnected_client_frees_its_slot() {
    let s = Serve::start(&["--no-proposer", "--max-queue", "1"]);
    let c = s.client(None);
    let running = spawn_predict(&c, &LONG);
    s.wait_metric(
        r#"graspmolmo_stage_duration_seconds_count{stage="queue"}"#,
        1.0,
    );
    // One waits behind it: written in full, then the client goes away.
    let body = serde_json::to_vec(&request(&TASKS[..1])).unwrap();
    let mut raw = TcpStream::connect(&s.addr).unwrap();
    write!(
        raw,
        "POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .unwrap();
    raw.write_all(&body).unwrap();
    s.wait_metric("graspmolmo_queue_depth", 1.0);
    // The queue (1) is full: a third request is turned away at once, with Retry-After.
    let (status, retry, v) = post_raw(&s.addr, "/v1/predict", &body, &[]);
    assert_eq!(status, 503, "{v}");
    assert!(
        retry.parse::<u64>().is_ok_and(|r| r >= 1),
        "Retry-After {retry:?}"
    );
    assert!(matches!(
        c.predict(&request(&TASKS[..1])),
        Err(ClientError::Busy { .. })
    ));
    drop(raw);
    s.wait_metric(
        r#"graspmolmo_requests_total{endpoint="/v1/predict",status="499"}"#,
        1.0,
    );
    s.wait_metric("graspmolmo_queue_depth", 0.0);
    assert_eq!(
        s.metric(r#"graspmolmo_dropped_work_total{reason="disconnect"}"#),
        1.0
    );
    // Its slot is free while the long request still runs: this one is admitted and answered.
    let next = spawn_predict(&c, &TASKS[..1]);
    let first = running.join().unwrap().unwrap();
    assert_eq!(first.len(), LONG.len());
    assert_eq!(next.join().unwrap().unwrap().len(), 1);
    // The abandoned request never ran: the worker started two jobs.
    assert_eq!(
        s.metric(r#"graspmolmo_stage_duration_seconds_count{stage="queue"}"#),
        2.0
    );
}

#[test]
fn a_timed_out_request_is_504_and_its_work_is_dropped() {
    let s = Serve::start(&["--no-proposer", "--request-timeout", "300ms"]);
    let (status, _, v) = post_raw(
        &s.addr,
        "/v1/predict",
        &serde_json::to_vec(&request(&LONG)).unwrap(),
        &[],
    );
    assert_eq!(status, 504, "{v}");
    assert_eq!(
        s.metric(r#"graspmolmo_dropped_work_total{reason="timeout"}"#),
        1.0
    );
    // The worker stopped mid-generation: no task of it was finished or matched.
    s.wait_metric("graspmolmo_queue_depth", 0.0);
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(
        s.metric(r#"graspmolmo_stage_duration_seconds_count{stage="match"}"#),
        0.0
    );
    assert!(s.client(None).ready().unwrap());
}

#[test]
fn sigterm_finishes_requests_in_flight_then_exits_0() {
    let mut s = Serve::start(&["--no-proposer"]);
    let c = s.client(None);
    let expected = predict_local(&TASKS[..2]);
    let in_flight = spawn_predict(&c, &TASKS[..2]);
    s.wait_metric(
        r#"graspmolmo_stage_duration_seconds_count{stage="queue"}"#,
        1.0,
    );
    // The shell's builtin kill: no procps needed.
    let kill = Command::new("sh")
        .args(["-c", &format!("kill -TERM {}", s.pid())])
        .status()
        .unwrap();
    assert!(kill.success());
    let answer: Vec<Value> = in_flight
        .join()
        .unwrap()
        .unwrap()
        .into_iter()
        .map(|p| serde_json::to_value(p).unwrap())
        .collect();
    assert_same(&answer, &expected);
    let t = Instant::now();
    let status = loop {
        if let Some(st) = s.child.try_wait().unwrap() {
            break st;
        }
        assert!(t.elapsed() < Duration::from_secs(30), "serve did not exit");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(status.code(), Some(0));
    assert!(TcpStream::connect(&s.addr).is_err(), "still accepting");
}

#[test]
fn plan_answers_what_execute_dry_run_prints() {
    let dir = tempfile::tempdir().unwrap();
    let s = Serve::start(&["--no-proposer"]);
    let prediction = served(&s.client(None), &TASKS[..1]).remove(0);
    let pred_path = dir.path().join("prediction.json");
    std::fs::write(&pred_path, serde_json::to_vec(&prediction).unwrap()).unwrap();
    let o = bin()
        .arg("execute")
        .arg("--prediction")
        .arg(&pred_path)
        .arg("--calibration")
        .arg(scene("calibration.json"))
        .args(["--robot", "sim", "--dry-run", "--json"])
        .output()
        .unwrap();
    let cli: Value = serde_json::from_slice(&o.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&o.stderr)));
    let req = graspmolmo_infer::api::PlanRequest {
        prediction,
        calibration: serde_json::from_slice(&read("calibration.json")).unwrap(),
        start_joints: None,
        depth: None,
        depth_scale: 0.001,
        intrinsics: None,
        limits: None,
    };
    let served = s.client(None).plan(&req).unwrap();
    assert_eq!(served, cli);
    assert!(
        matches!(cli["status"].as_str(), Some("planned" | "refused")),
        "{cli}"
    );
    // A calibration that is not rigid is the request's fault, named.
    let mut bad = serde_json::to_value(&req).unwrap();
    bad["calibration"]["base_from_camera"][0][0] = Value::from(2.0);
    let (status, _, v) = post_raw(&s.addr, "/v1/plan", &serde_json::to_vec(&bad).unwrap(), &[]);
    assert_eq!(
        (status, v["error"]["field"].as_str()),
        (400, Some("calibration")),
        "{v}"
    );
}

#[test]
fn propose_answers_what_propose_json_prints() {
    let Some(ckpt) = graspmolmo_tests::proposer_checkpoint() else {
        return;
    };
    let ckpt_arg = ckpt.to_str().unwrap().to_string();
    let s = Serve::start(&["--proposer-checkpoint", &ckpt_arg]);
    let dir = tempfile::tempdir().unwrap();
    let out: PathBuf = dir.path().join("grasps.npy");
    let o = bin()
        .arg("propose")
        .args(sample_scene_depth_args())
        .arg("--camera-pose")
        .arg(scene("camera_pose.json"))
        .arg("--proposer-checkpoint")
        .arg(&ckpt)
        .arg("--out")
        .arg(&out)
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cli: Value = serde_json::from_slice(&o.stdout).unwrap();
    let req = graspmolmo_infer::api::ProposeRequest {
        depth: Base64(read("depth.png")),
        depth_scale: 0.001,
        depth_8bit: false,
        intrinsics: serde_json::from_slice(&read("intrinsics.json")).unwrap(),
        camera_pose: Some(serde_json::from_slice(&read("camera_pose.json")).unwrap()),
        mask: None,
        proposer: Default::default(),
    };
    let served = s.client(None).propose(&req).unwrap();
    for k in [
        "grasps",
        "world_from_camera",
        "points_used",
        "collisions_removed",
    ] {
        assert_eq!(served[k], cli[k], "{k}");
    }
    assert!(!cli["grasps"].as_array().unwrap().is_empty());
    // And predict with "propose": true chooses among those grasps.
    let mut r = request(&TASKS[..1]);
    r.candidates = None;
    r.propose = true;
    r.camera_pose = req.camera_pose;
    let p = s.client(None).predict(&r).unwrap().remove(0);
    assert!(p.timings.propose_ms.is_some());
    if let graspmolmo_infer::Outcome::Chosen { index, pose, .. } = p.outcome {
        assert_eq!(
            serde_json::to_value(pose).unwrap(),
            cli["grasps"][index]["pose"]
        );
    }
}

/// The status code of the first line a raw connection reads back (0: closed without an answer).
fn status_of(stream: &mut TcpStream) -> u16 {
    use std::io::Read;
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let mut buf = Vec::new();
    let mut byte = [0u8; 1];
    while !buf.ends_with(b"\r\n") {
        match stream.read(&mut byte) {
            Ok(1) => buf.push(byte[0]),
            _ => break,
        }
    }
    String::from_utf8_lossy(&buf)
        .split(' ')
        .nth(1)
        .and_then(|c| c.trim().parse().ok())
        .unwrap_or(0)
}

/// Whether the server closed `stream` within `within` (reads end, or the connection resets).
fn closed_within(stream: &mut TcpStream, within: Duration) -> bool {
    use std::io::Read;
    stream.set_read_timeout(Some(within)).unwrap();
    let mut buf = [0u8; 512];
    loop {
        match stream.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => continue,
            Err(e) => {
                return !matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                )
            }
        }
    }
}

#[test]
fn slow_idle_oversized_and_nested_clients_are_cut_off_while_healthz_answers() {
    let s = Serve::start(&[
        "--no-proposer",
        "--max-connections",
        "6",
        "--header-timeout",
        "1s",
        "--request-timeout",
        "3s",
    ]);
    let c = s.client(None);
    // A head over 64 KiB: 431 (the server may close before the client has written it all).
    let mut big = TcpStream::connect(&s.addr).unwrap();
    let _ = write!(
        big,
        "GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: {}\r\n\r\n",
        "a".repeat(65 << 10)
    );
    assert_eq!(status_of(&mut big), 431);
    drop(big);
    // JSON nested 100,000 deep: 400, and the server is still there.
    let (status, _, v) = post_raw(&s.addr, "/v1/predict", "[".repeat(100_000).as_bytes(), &[]);
    assert_eq!(status, 400, "{v}");
    // A head trickled a line at a time is cut off after --header-timeout, however it trickles;
    // meanwhile /healthz answers.
    let t = Instant::now();
    let mut slow = TcpStream::connect(&s.addr).unwrap();
    slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .unwrap();
    let trickle = {
        let mut w = slow.try_clone().unwrap();
        std::thread::spawn(move || {
            for i in 0..40 {
                if write!(w, "X-{i}: y\r\n").is_err() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        })
    };
    assert!(c.ready().unwrap());
    assert!(closed_within(&mut slow, Duration::from_secs(20)));
    let took = t.elapsed();
    assert!(
        took >= Duration::from_millis(900) && took < Duration::from_secs(6),
        "the trickled head was cut off after {took:?} (--header-timeout 1s)"
    );
    trickle.join().unwrap();
    s.wait_metric_until(
        r#"graspmolmo_connections_closed_total{reason="header_timeout"}"#,
        ">= 1",
        |v| v >= 1.0,
    );
    // Twenty idle connections against a limit of six: each newcomer takes the place of the one
    // idle the longest, so /healthz still answers.
    let idle: Vec<TcpStream> = (0..20)
        .map(|_| TcpStream::connect(&s.addr).unwrap())
        .collect();
    for _ in 0..3 {
        assert!(c.ready().unwrap());
    }
    // Those that came while every other place was already being vacated got a 503.
    let evicted = s.metric(r#"graspmolmo_connections_closed_total{reason="evicted"}"#);
    let refused = s.metric(r#"graspmolmo_connections_closed_total{reason="refused"}"#);
    assert!(
        evicted >= 1.0 && evicted + refused >= 14.0,
        "{evicted} evicted, {refused} refused"
    );
    drop(idle);
    // Until only the metrics request's own connection is open (the client's kept-alive one
    // closes after --header-timeout).
    s.wait_metric("graspmolmo_connections", 1.0);
    // Six connections each with a request in flight (a body that never comes): none is idle, so
    // a seventh is refused with 503; the six get 408 at --request-timeout, then there is room.
    let plan = "POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Length: 1000\r\n\r\n{";
    let mut stuck: Vec<TcpStream> = (0..6)
        .map(|_| {
            let mut t = TcpStream::connect(&s.addr).unwrap();
            t.write_all(plan.as_bytes()).unwrap();
            t
        })
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    let mut seventh = TcpStream::connect(&s.addr).unwrap();
    write!(seventh, "GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    assert_eq!(status_of(&mut seventh), 503);
    for t in &mut stuck {
        assert_eq!(status_of(t), 408);
    }
    drop(stuck);
    assert!(c.ready().unwrap());
    assert!(s.metric(r#"graspmolmo_connections_closed_total{reason="refused"}"#) > refused);
}
