//! The `graspmolmo` ROS 2 node: its topics (RealSense driver names by default, each remappable),
//! their QoS, and the loop that answers each task on the newest complete frame and publishes
//! the chosen grasp, the ranking, the description, an overlay, RViz markers and a diagnostic.
//! Three threads: ros2-client's spinner (discovery and the ROS graph), a receiver that files
//! incoming messages and queues tasks, and the caller's, which runs the model. Bad input is
//! published as an ERROR diagnostic and logged, and the node goes on.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Duration;

use futures::StreamExt;
use graspmolmo_core::{CameraFromGrasp, RgbdFrame, WorldFromCamera};
use graspmolmo_predict::matcher::MatchOptions;
use graspmolmo_predict::{
    candidate_sets, CandidateSource, ContactGraspNetProposer, FrameRef, GraspPredictor, Outcome,
    Prediction, ProposeOptions,
};
use ros2_client::{
    qos::{History, Reliability, WhenFull},
    Context, ContextOptions, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher,
    QosProfile,
};
use serde::{de::DeserializeOwned, Serialize};

use crate::convert::{
    depth_from_image, grasp_markers, grasps_from_pose_array, image_from_rgb, intrinsics_from_info,
    pose_from_grasp, rgb_from_image,
};
use crate::error::{Result, Ros2Error};
use crate::msgs::builtin_interfaces::Time;
use crate::msgs::diagnostic_msgs::{DiagnosticArray, DiagnosticStatus, KeyValue, ERROR, OK};
use crate::msgs::geometry_msgs::{PoseArray, PoseStamped};
use crate::msgs::sensor_msgs::{CameraInfo, Image};
use crate::msgs::std_msgs::{self, Header};
use crate::msgs::visualization_msgs::MarkerArray;
use crate::sync::{FrameSync, SyncTopics};

/// The node's topics; the defaults are the RealSense ROS 2 driver's names for the inputs and
/// `/graspmolmo/...` for the task and the results.
#[derive(Debug, Clone, PartialEq)]
pub struct Topics {
    pub rgb: String,
    pub depth: String,
    pub camera_info: String,
    pub task: String,
    pub candidates: String,
    pub grasp: String,
    pub ranked: String,
    pub description: String,
    pub overlay: String,
    pub markers: String,
    pub diagnostics: String,
}

impl Default for Topics {
    fn default() -> Self {
        Self {
            rgb: "/camera/color/image_raw".into(),
            depth: "/camera/aligned_depth_to_color/image_raw".into(),
            camera_info: "/camera/color/camera_info".into(),
            task: "/graspmolmo/task".into(),
            candidates: "/graspmolmo/candidates".into(),
            grasp: "/graspmolmo/grasp".into(),
            ranked: "/graspmolmo/ranked".into(),
            description: "/graspmolmo/description".into(),
            overlay: "/graspmolmo/overlay".into(),
            markers: "/graspmolmo/markers".into(),
            diagnostics: "/diagnostics".into(),
        }
    }
}

/// A remapping rule, `FROM:=TO` as on a ROS command line (`-r FROM:=TO`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Remap {
    pub from: String,
    pub to: String,
}

impl std::str::FromStr for Remap {
    type Err = Ros2Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.split_once(":=") {
            Some((from, to)) if !from.is_empty() && !to.is_empty() => Ok(Self {
                from: from.to_string(),
                to: to.to_string(),
            }),
            _ => Err(Ros2Error::Name {
                name: s.to_string(),
                why: "a remapping is FROM:=TO (e.g. /camera/color/image_raw:=/cam/rgb)".into(),
            }),
        }
    }
}

fn absolute(name: &str) -> String {
    if name.starts_with('/') {
        name.to_string()
    } else {
        format!("/{name}")
    }
}

impl Topics {
    fn entries_mut(&mut self) -> [&mut String; 11] {
        [
            &mut self.rgb,
            &mut self.depth,
            &mut self.camera_info,
            &mut self.task,
            &mut self.candidates,
            &mut self.grasp,
            &mut self.ranked,
            &mut self.description,
            &mut self.overlay,
            &mut self.markers,
            &mut self.diagnostics,
        ]
    }

    /// Applies remapping rules to the default names (`FROM` with or without its leading `/`);
    /// a rule whose `FROM` is none of the node's topics is an error listing them.
    pub fn remap(&mut self, rules: &[Remap]) -> Result<()> {
        let names: Vec<String> = Topics::default()
            .entries_mut()
            .iter()
            .map(|s| s.to_string())
            .collect();
        for rule in rules {
            let from = absolute(&rule.from);
            let Some(i) = names.iter().position(|n| *n == from) else {
                return Err(Ros2Error::Name {
                    name: rule.from.clone(),
                    why: format!("not a topic of the node (its topics: {})", names.join(", ")),
                });
            };
            *self.entries_mut()[i] = rule.to.clone();
        }
        Ok(())
    }
}

/// Where the candidate grasps of a frame come from.
#[derive(Debug, Clone)]
pub enum CandidatesFrom {
    /// The built-in Contact-GraspNet on the frame's cloud (`pose`: world-from-camera, estimated
    /// from the cloud when absent).
    Proposer {
        options: ProposeOptions,
        pose: Option<WorldFromCamera>,
    },
    /// A `geometry_msgs/PoseArray` on the candidates topic, in the camera frame, stamped with
    /// the frame's stamp.
    Topic,
}

/// How the node runs.
#[derive(Debug, Clone)]
pub struct NodeConfig {
    pub name: String,
    pub namespace: String,
    pub topics: Topics,
    /// Seconds between the colour image's stamp and its depth image's, camera info's and
    /// candidates' stamps for them to pair (approximate time).
    pub sync_tolerance: f64,
    /// A task is refused when the newest complete frame is older than this many seconds (by
    /// this computer's clock); `None` accepts any age (a simulated clock, a recorded bag).
    pub max_frame_age: Option<f64>,
    pub candidates: CandidatesFrom,
    /// The DDS domain (`ROS_DOMAIN_ID`).
    pub domain_id: u16,
    /// How many of the next-ranked candidates get a marker beside the chosen grasp.
    pub ranked_markers: usize,
}

impl Default for NodeConfig {
    fn default() -> Self {
        Self {
            name: "graspmolmo".into(),
            namespace: "/".into(),
            topics: Topics::default(),
            sync_tolerance: 0.05,
            max_frame_age: Some(5.0),
            candidates: CandidatesFrom::Proposer {
                options: ProposeOptions::default(),
                pose: None,
            },
            domain_id: 0,
            ranked_markers: 9,
        }
    }
}

/// The domain of `ROS_DOMAIN_ID` (0 when unset); an unusable value is an error naming it.
pub fn domain_id_from_env() -> Result<u16> {
    match std::env::var("ROS_DOMAIN_ID") {
        Err(_) => Ok(0),
        Ok(v) if v.trim().is_empty() => Ok(0),
        Ok(v) => match v.trim().parse::<u16>() {
            Ok(d) if d <= 232 => Ok(d),
            _ => Err(Ros2Error::Name {
                name: v,
                why: "ROS_DOMAIN_ID must be a number from 0 to 232".into(),
            }),
        },
    }
}

fn create_err(what: impl Into<String>) -> impl FnOnce(ros2_client::CreateError) -> Ros2Error {
    let what = what.into();
    move |e| Ros2Error::Create {
        what,
        why: format!("{e:?}"),
    }
}

/// Inputs from the camera: best effort (matches reliable and best-effort publishers alike),
/// the last few kept.
const SENSOR_QOS: QosProfile =
    QosProfile::subscription_default().history(History::KeepLast { depth: 5 });
/// Tasks and results: reliable.
const RELIABLE_QOS: QosProfile = QosProfile::publisher_default()
    .reliability(Reliability::Reliable {
        when_full: WhenFull::DEFAULT,
    })
    .history(History::KeepLast { depth: 10 });

fn topic_name(name: &str) -> Result<Name> {
    Name::parse(name).map_err(|e| Ros2Error::Name {
        name: name.to_string(),
        why: format!("{e:?}"),
    })
}

fn subscription<M: 'static + DeserializeOwned>(
    node: &mut Node,
    name: &str,
    ty: (&str, &str),
    qos: QosProfile,
) -> Result<ros2_client::Subscription<M>> {
    let topic = node
        .create_topic(&topic_name(name)?, MessageTypeName::new(ty.0, ty.1), &qos)
        .map_err(create_err(format!("topic {name}")))?;
    node.create_subscription(&topic, Some(qos))
        .map_err(create_err(format!("subscription to {name}")))
}

fn publisher<M: Serialize>(node: &mut Node, name: &str, ty: (&str, &str)) -> Result<Publisher<M>> {
    let topic = node
        .create_topic(
            &topic_name(name)?,
            MessageTypeName::new(ty.0, ty.1),
            &RELIABLE_QOS,
        )
        .map_err(create_err(format!("topic {name}")))?;
    node.create_publisher(&topic, Some(RELIABLE_QOS))
        .map_err(create_err(format!("publisher of {name}")))
}

/// The results' publishers.
struct Outputs {
    grasp: Publisher<PoseStamped>,
    ranked: Publisher<PoseArray>,
    description: Publisher<std_msgs::String>,
    overlay: Publisher<Image>,
    markers: Publisher<MarkerArray>,
    diagnostics: Mutex<Publisher<DiagnosticArray>>,
}

fn publish<M: Serialize + std::fmt::Debug>(p: &Publisher<M>, topic: &str, m: M) {
    if let Err(e) = p.publish(m) {
        tracing::warn!("cannot publish on {topic}: {e}");
    }
}

impl Outputs {
    fn diagnostic(&self, topic: &str, node: &str, level: u8, message: &str, values: Vec<KeyValue>) {
        let status = DiagnosticStatus {
            level,
            name: format!("{node}: grasp prediction"),
            message: message.to_string(),
            hardware_id: node.to_string(),
            values,
        };
        let msg = DiagnosticArray {
            header: Header {
                stamp: Time::now(),
                frame_id: String::new(),
            },
            status: vec![status],
        };
        match self.diagnostics.lock() {
            Ok(p) => publish(&p, topic, msg),
            Err(_) => tracing::warn!("cannot publish on {topic}: a publisher thread panicked"),
        }
    }
}

/// An incoming message, filed by the receiver thread.
enum Incoming {
    Rgb(Image),
    Depth(Image),
    Info(Box<CameraInfo>),
    Candidates(PoseArray),
    Task(std_msgs::String),
}

/// A subscription's messages as `Incoming`, each with the topic it came on.
fn tagged<'a, M: 'static + DeserializeOwned>(
    sub: &'a ros2_client::Subscription<M>,
    topic: &str,
    wrap: fn(M) -> Incoming,
) -> futures::stream::LocalBoxStream<'a, (String, ros2_client::ReadResult<Incoming>)> {
    let topic = topic.to_string();
    sub.async_stream()
        .map(move |r| (topic.clone(), r.map(|(m, _)| wrap(m))))
        .boxed_local()
}

/// Runs the node until `stop` is set: the model (`predictor`) is loaded once by the caller;
/// `proposer` is needed with [`CandidatesFrom::Proposer`]. Returns when stopped, or with an
/// error when the node cannot start (a name, a DDS entity).
pub fn run(
    config: &NodeConfig,
    predictor: &GraspPredictor,
    mut proposer: Option<ContactGraspNetProposer>,
    stop: Arc<AtomicBool>,
) -> Result<()> {
    let topics = &config.topics;
    if matches!(config.candidates, CandidatesFrom::Proposer { .. }) && proposer.is_none() {
        return Err(Ros2Error::Create {
            what: "node".into(),
            why: "candidates from the proposer need a loaded proposer".into(),
        });
    }
    let context = Context::with_options(ContextOptions::new().domain_id(config.domain_id))
        .map_err(create_err("DDS participant"))?;
    let node_name =
        NodeName::new(&config.namespace, &config.name).map_err(|e| Ros2Error::Name {
            name: format!("{} in {}", config.name, config.namespace),
            why: format!("{e:?}"),
        })?;
    let mut node = context
        .new_node(node_name, NodeOptions::new().enable_rosout(true))
        .map_err(|e| Ros2Error::Create {
            what: "node".into(),
            why: format!("{e:?}"),
        })?;
    let full_name = node.fully_qualified_name();

    let image_ty = ("sensor_msgs", "Image");
    let rgb_sub = subscription::<Image>(&mut node, &topics.rgb, image_ty, SENSOR_QOS)?;
    let depth_sub = subscription::<Image>(&mut node, &topics.depth, image_ty, SENSOR_QOS)?;
    let info_sub = subscription::<CameraInfo>(
        &mut node,
        &topics.camera_info,
        ("sensor_msgs", "CameraInfo"),
        SENSOR_QOS,
    )?;
    let task_sub = subscription::<std_msgs::String>(
        &mut node,
        &topics.task,
        ("std_msgs", "String"),
        RELIABLE_QOS,
    )?;
    let cand_sub = match config.candidates {
        CandidatesFrom::Topic => Some(subscription::<PoseArray>(
            &mut node,
            &topics.candidates,
            ("geometry_msgs", "PoseArray"),
            RELIABLE_QOS.reliability(Reliability::BestEffort),
        )?),
        CandidatesFrom::Proposer { .. } => None,
    };
    let outputs = Arc::new(Outputs {
        grasp: publisher(&mut node, &topics.grasp, ("geometry_msgs", "PoseStamped"))?,
        ranked: publisher(&mut node, &topics.ranked, ("geometry_msgs", "PoseArray"))?,
        description: publisher(&mut node, &topics.description, ("std_msgs", "String"))?,
        overlay: publisher(&mut node, &topics.overlay, image_ty)?,
        markers: publisher(
            &mut node,
            &topics.markers,
            ("visualization_msgs", "MarkerArray"),
        )?,
        diagnostics: Mutex::new(publisher(
            &mut node,
            &topics.diagnostics,
            ("diagnostic_msgs", "DiagnosticArray"),
        )?),
    });
    let spinner = node.spinner().map_err(create_err("spinner"))?;
    let spin_thread = std::thread::Builder::new()
        .name("ros2-spinner".into())
        .spawn(move || {
            if let Err(e) = futures::executor::block_on(spinner.spin()) {
                tracing::error!("the ROS 2 spinner stopped: {e:?}");
            }
        })
        .map_err(|e| Ros2Error::Create {
            what: "spinner thread".into(),
            why: e.to_string(),
        })?;

    let sync = Arc::new(Mutex::new(FrameSync::new(SyncTopics {
        rgb: topics.rgb.clone(),
        depth: topics.depth.clone(),
        camera_info: topics.camera_info.clone(),
        candidates: topics.candidates.clone(),
    })));
    let (task_tx, task_rx) = mpsc::channel::<String>();
    let (stop_rx_tx, stop_rx) = futures::channel::oneshot::channel::<()>();
    let receiver = {
        let sync = sync.clone();
        let outputs = outputs.clone();
        let topics = topics.clone();
        let full_name = full_name.clone();
        std::thread::Builder::new()
            .name("ros2-receiver".into())
            .spawn(move || {
                let mut streams = vec![
                    tagged(&rgb_sub, &topics.rgb, Incoming::Rgb),
                    tagged(&depth_sub, &topics.depth, Incoming::Depth),
                    tagged(&info_sub, &topics.camera_info, |m| {
                        Incoming::Info(Box::new(m))
                    }),
                    tagged(&task_sub, &topics.task, Incoming::Task),
                ];
                if let Some(c) = &cand_sub {
                    streams.push(tagged(c, &topics.candidates, Incoming::Candidates));
                }
                let mut all = futures::stream::select_all(streams);
                let receive = async {
                    while let Some((topic, item)) = all.next().await {
                        let m = match item {
                            Ok(m) => m,
                            Err(e) => {
                                let why = format!("{topic}: cannot read a message: {e:?}");
                                tracing::warn!("{why}");
                                outputs.diagnostic(
                                    &topics.diagnostics,
                                    &full_name,
                                    ERROR,
                                    &why,
                                    vec![],
                                );
                                continue;
                            }
                        };
                        let Ok(mut s) = sync.lock() else { return };
                        match m {
                            Incoming::Rgb(m) => s.push_rgb(m),
                            Incoming::Depth(m) => s.push_depth(m),
                            Incoming::Info(m) => s.push_info(*m),
                            Incoming::Candidates(m) => s.push_candidates(m),
                            Incoming::Task(t) => {
                                if task_tx.send(t.data).is_err() {
                                    return;
                                }
                            }
                        }
                    }
                };
                futures::executor::block_on(futures::future::select(Box::pin(receive), stop_rx));
            })
            .map_err(|e| Ros2Error::Create {
                what: "receiver thread".into(),
                why: e.to_string(),
            })?
    };
    tracing::info!(
        "ROS 2 node {full_name} (domain {}) answers tasks on {} with the frames of {}, {} and {}{}",
        config.domain_id,
        topics.task,
        topics.rgb,
        topics.depth,
        topics.camera_info,
        match config.candidates {
            CandidatesFrom::Topic => format!(" and the candidates of {}", topics.candidates),
            CandidatesFrom::Proposer { .. } => " (candidates from Contact-GraspNet)".into(),
        }
    );
    let answerer = Answerer {
        config,
        predictor,
        sync: &sync,
        outputs: &outputs,
        node: &full_name,
    };
    while !stop.load(Ordering::SeqCst) {
        match task_rx.recv_timeout(Duration::from_millis(100)) {
            Ok(task) => answerer.answer(&task, proposer.as_mut()),
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    let _ = stop_rx_tx.send(());
    let _ = receiver.join();
    node.stop_spinner();
    let _ = spin_thread.join();
    Ok(())
}

/// What answering one task needs.
struct Answerer<'a> {
    config: &'a NodeConfig,
    predictor: &'a GraspPredictor,
    sync: &'a Mutex<FrameSync>,
    outputs: &'a Outputs,
    node: &'a str,
}

/// One answered task: the frame's header and what was chosen (`index` into `candidates`, and
/// the matcher's ranking).
struct Answer {
    header: Header,
    prediction: Prediction,
    index: usize,
    ranking: Vec<graspmolmo_predict::matcher::CandidateMatch>,
    candidates: Vec<CameraFromGrasp>,
    rgb: graspmolmo_core::RgbImage,
    intrinsics: graspmolmo_core::Intrinsics,
}

impl Answerer<'_> {
    fn answer(&self, task: &str, proposer: Option<&mut ContactGraspNetProposer>) {
        let topics = &self.config.topics;
        tracing::info!("task {task:?}");
        match self.predict(task, proposer) {
            Ok(a) => self.publish(task, a),
            // Bad input, no frame, an answer without a point: said, and the node goes on.
            Err(e) => {
                let why = e.to_string();
                tracing::warn!("task {task:?}: {why}");
                self.outputs.diagnostic(
                    &topics.diagnostics,
                    self.node,
                    ERROR,
                    &why,
                    vec![KeyValue {
                        key: "task".into(),
                        value: task.into(),
                    }],
                );
            }
        }
    }

    fn predict(
        &self,
        task: &str,
        proposer: Option<&mut ContactGraspNetProposer>,
    ) -> Result<Answer> {
        let (config, topics) = (self.config, &self.config.topics);
        let need_candidates = matches!(config.candidates, CandidatesFrom::Topic);
        let frame = self
            .sync
            .lock()
            .map_err(|_| Ros2Error::NoFrame("the receiver thread panicked".into()))?
            .latest(config.sync_tolerance, need_candidates)
            .map_err(Ros2Error::NoFrame)?;
        let header = frame.rgb.header.clone();
        if let Some(max) = config.max_frame_age {
            let age = Time::now().as_secs_f64() - header.stamp.as_secs_f64();
            if age > max {
                return Err(Ros2Error::NoFrame(format!(
                    "the newest complete frame (stamp {}.{:09}) is {age:.1} s old, older than the \
                     maximum frame age of {max} s (a stopped camera, or another clock: see \
                     --max-frame-age)",
                    header.stamp.sec, header.stamp.nanosec
                )));
            }
        }
        let rgb = rgb_from_image(&frame.rgb, &topics.rgb)?;
        let depth = depth_from_image(&frame.depth, &topics.depth)?;
        let k = intrinsics_from_info(&frame.info, &topics.camera_info)?;
        let info_size = (frame.info.width as usize, frame.info.height as usize);
        if info_size != (0, 0) && info_size != (rgb.width, rgb.height) {
            return Err(Ros2Error::input(
                &topics.camera_info,
                format!(
                    "the camera info is for {}x{} images, the colour image is {}x{}",
                    info_size.0, info_size.1, rgb.width, rgb.height
                ),
            ));
        }
        let rgbd = RgbdFrame::new(rgb, depth, k).map_err(|e| {
            Ros2Error::input(
                &topics.depth,
                format!("{e} (the depth image must be aligned to the colour image)"),
            )
        })?;
        let cloud = rgbd.cloud();
        let candidates = match (&config.candidates, &frame.candidates) {
            (CandidatesFrom::Topic, Some(set)) => {
                if !set.header.frame_id.is_empty()
                    && !header.frame_id.is_empty()
                    && set.header.frame_id != header.frame_id
                {
                    return Err(Ros2Error::input(
                        &topics.candidates,
                        format!(
                            "the candidates are in frame {:?}, the colour image in {:?}: publish \
                             them in the camera's optical frame",
                            set.header.frame_id, header.frame_id
                        ),
                    ));
                }
                grasps_from_pose_array(set, &topics.candidates)?
            }
            (CandidatesFrom::Topic, None) => {
                return Err(Ros2Error::NoFrame(format!(
                    "no candidate set on {}",
                    topics.candidates
                )))
            }
            (CandidatesFrom::Proposer { options, pose }, _) => {
                let source = CandidateSource::Propose {
                    options: options.clone(),
                    pose: *pose,
                };
                let (mut sets, _) = candidate_sets(
                    &source,
                    proposer,
                    &cloud,
                    "try a lower --threshold, or --candidates topic",
                )?;
                sets.remove(0)
            }
        };
        let prediction = self.predictor.predict(
            FrameRef {
                rgb: &rgbd.rgb,
                cloud: &cloud,
                intrinsics: &rgbd.intrinsics,
            },
            task,
            &candidates,
        )?;
        let (index, ranking) = match &prediction.outcome {
            Outcome::Chosen { index, ranking, .. } => (*index, ranking.clone()),
            Outcome::NoPoint { reason, raw_text } => {
                return Err(Ros2Error::NoPoint {
                    reason: reason.clone(),
                    answer: raw_text.clone(),
                })
            }
        };
        Ok(Answer {
            header,
            prediction,
            index,
            ranking,
            candidates,
            rgb: rgbd.rgb,
            intrinsics: rgbd.intrinsics,
        })
    }

    fn publish(&self, task: &str, a: Answer) {
        let (topics, out) = (&self.config.topics, self.outputs);
        let p = &a.prediction;
        let text = p.description.clone().unwrap_or_else(|| p.text.clone());
        let gripper = MatchOptions::default().gripper;
        let (index, ranking) = (&a.index, &a.ranking);
        let chosen = a.candidates[*index];
        let ranked: Vec<CameraFromGrasp> = ranking.iter().map(|c| a.candidates[c.index]).collect();
        publish(
            &out.grasp,
            &topics.grasp,
            PoseStamped {
                header: a.header.clone(),
                pose: pose_from_grasp(&chosen),
            },
        );
        publish(
            &out.ranked,
            &topics.ranked,
            PoseArray {
                header: a.header.clone(),
                poses: ranked.iter().map(pose_from_grasp).collect(),
            },
        );
        publish(
            &out.description,
            &topics.description,
            std_msgs::String { data: text.clone() },
        );
        let overlay =
            graspmolmo_predict::draw::draw_prediction(&a.rgb, &a.intrinsics, p, None, &gripper);
        publish(
            &out.overlay,
            &topics.overlay,
            image_from_rgb(&overlay, &a.header),
        );
        let next = ranked
            .iter()
            .skip(1)
            .take(self.config.ranked_markers)
            .copied()
            .collect::<Vec<_>>();
        publish(
            &out.markers,
            &topics.markers,
            grasp_markers(&a.header, &chosen, &next, &gripper, &text),
        );
        let t = &p.timings;
        let kv = |k: &str, v: String| KeyValue {
            key: k.into(),
            value: v,
        };
        let mut values = vec![
            kv("task", task.into()),
            kv("chosen", index.to_string()),
            kv("candidates", a.candidates.len().to_string()),
            kv("description", text.clone()),
            kv(
                "stamp",
                format!("{}.{:09}", a.header.stamp.sec, a.header.stamp.nanosec),
            ),
            kv("vision_ms", format!("{:.1}", t.vision_ms)),
            kv("prefill_ms", format!("{:.1}", t.prefill_ms)),
            kv("decode_ms", format!("{:.1}", t.decode_ms)),
            kv("match_ms", format!("{:.1}", t.match_ms)),
        ];
        if let Some(pt) = &p.point {
            values.push(kv("point", format!("{} {}", pt.x, pt.y)));
        }
        tracing::info!(
            "task {task:?}: grasp {index} of {} ({text})",
            a.candidates.len()
        );
        out.diagnostic(
            &topics.diagnostics,
            self.node,
            OK,
            &format!("grasp {index} chosen for {task:?}"),
            values,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn remapping_renames_the_default_topics_and_refuses_unknown_ones() {
        let mut t = Topics::default();
        let rules: Vec<Remap> = [
            "/camera/color/image_raw:=/cam/rgb",
            "graspmolmo/task:=/robot/task",
        ]
        .iter()
        .map(|r| r.parse().unwrap())
        .collect();
        t.remap(&rules).unwrap();
        assert_eq!(t.rgb, "/cam/rgb");
        assert_eq!(t.task, "/robot/task");
        assert_eq!(t.depth, Topics::default().depth);
        let bad: Remap = "/nope:=/x".parse().unwrap();
        let e = t.remap(&[bad]).unwrap_err().to_string();
        assert!(
            e.contains("\"/nope\"") && e.contains("/camera/color/image_raw"),
            "{e}"
        );
        assert!("no-separator".parse::<Remap>().is_err());
        assert!(":=/x".parse::<Remap>().is_err());
    }
}
