//! `graspmolmo ros2`: the predictor as a ROS 2 node (graspmolmo-ros2), the model loaded once;
//! the topics, QoS and behaviour are docs/ros2.md's.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use clap::ValueEnum;
use graspmolmo_data::PromptTemplate;
use graspmolmo_infer::{GraspPredictor, InferError, PredictOptions};
use graspmolmo_ros2::{CandidatesFrom, NodeConfig, Remap, Topics};
use graspmolmo_weights::hub::ModelSource;

use super::propose::ProposerArgs;
use super::DtypeArg;

/// Where the node's candidate grasps come from.
#[derive(Clone, Copy, ValueEnum)]
pub enum CandidatesArg {
    /// Contact-GraspNet on each frame's cloud (see `graspmolmo fetch proposer`).
    Proposer,
    /// A geometry_msgs/PoseArray on the candidates topic (camera frame, the frame's stamp).
    Topic,
}

/// `graspmolmo ros2`.
#[derive(clap::Args)]
pub struct Ros2Cmd {
    /// Hugging Face repo id (default allenai/GraspMolmo; found in the hub cache) or a model folder.
    #[arg(long, default_value = graspmolmo_weights::hub::DEFAULT_REPO)]
    model: String,
    /// Revision of a hub model (branch, tag or commit).
    #[arg(long)]
    revision: Option<String>,
    #[arg(long, value_enum, default_value = "auto")]
    dtype: DtypeArg,
    /// Prompt template: graspmolmo (the original) or molmo-point (the paper's Molmo baseline).
    #[arg(long, default_value = "graspmolmo")]
    template: String,
    #[arg(long, default_value_t = 256)]
    max_new_tokens: usize,
    /// Drop candidates whose grasp point is a fallback farther than this (metres).
    #[arg(long)]
    max_fallback_distance: Option<f64>,
    /// Where the candidate grasps come from.
    #[arg(long, value_enum, default_value = "proposer")]
    candidates: CandidatesArg,
    #[command(flatten)]
    proposer: ProposerArgs,
    /// The node's name.
    #[arg(long, default_value = "graspmolmo")]
    node_name: String,
    /// The node's namespace.
    #[arg(long, default_value = "/")]
    namespace: String,
    /// Rename a topic, FROM:=TO as ROS's `-r` (repeatable), e.g.
    /// `-r /camera/color/image_raw:=/cam/rgb`; FROM is one of the default names (docs/ros2.md).
    #[arg(short = 'r', long = "remap", value_name = "FROM:=TO")]
    remap: Vec<String>,
    /// Seconds between the colour image's stamp and its depth image's, camera info's and
    /// candidates' for them to pair into one frame.
    #[arg(long, default_value_t = 0.05)]
    sync_tolerance: f64,
    /// Refuse tasks when the newest complete frame is older than this many seconds by this
    /// computer's clock; 0 accepts any age (a simulated clock, a bag played back).
    #[arg(long, default_value_t = 5.0)]
    max_frame_age: f64,
    /// How many next-ranked candidates get an RViz marker beside the chosen grasp.
    #[arg(long, default_value_t = 9)]
    ranked_markers: usize,
}

impl Ros2Cmd {
    pub fn run(self) -> anyhow::Result<u8> {
        let bad = |what: &'static str, why: String| InferError::Argument { what, why };
        let template = PromptTemplate::parse(&self.template).ok_or_else(|| {
            bad(
                "template",
                format!("{:?} is not graspmolmo or molmo-point", self.template),
            )
        })?;
        if !(self.sync_tolerance.is_finite() && self.sync_tolerance >= 0.0) {
            return Err(bad("sync-tolerance", "must be a number of seconds >= 0".into()).into());
        }
        if !(self.max_frame_age.is_finite() && self.max_frame_age >= 0.0) {
            return Err(bad("max-frame-age", "must be a number of seconds >= 0".into()).into());
        }
        let mut topics = Topics::default();
        let rules = self
            .remap
            .iter()
            .map(|r| r.parse::<Remap>())
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| bad("remap", e.to_string()))?;
        topics
            .remap(&rules)
            .map_err(|e| bad("remap", e.to_string()))?;
        let domain_id = graspmolmo_ros2::domain_id_from_env()
            .map_err(|e| bad("ROS_DOMAIN_ID", e.to_string()))?;
        let (candidates, proposer) = match self.candidates {
            CandidatesArg::Topic => (CandidatesFrom::Topic, None),
            CandidatesArg::Proposer => (
                CandidatesFrom::Proposer {
                    options: self.proposer.options(),
                    pose: self.proposer.camera_pose()?,
                },
                Some(self.proposer.load()?),
            ),
        };
        let config = NodeConfig {
            name: self.node_name,
            namespace: self.namespace,
            topics,
            sync_tolerance: self.sync_tolerance,
            max_frame_age: (self.max_frame_age > 0.0).then_some(self.max_frame_age),
            candidates,
            domain_id,
            ranked_markers: self.ranked_markers,
        };
        let options = PredictOptions::with(
            template,
            Some(self.max_new_tokens),
            self.max_fallback_distance,
        );
        let device = graspmolmo_model::default_device();
        let predictor = GraspPredictor::load(
            &ModelSource::parse(&self.model, self.revision.as_deref()),
            self.dtype,
            &device,
            options,
        )?;
        let stop = Arc::new(AtomicBool::new(false));
        {
            let stop = stop.clone();
            std::thread::Builder::new()
                .name("signals".into())
                .spawn(move || {
                    if let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                        .enable_all()
                        .build()
                    {
                        rt.block_on(graspmolmo_infer::serve::shutdown_signal());
                        stop.store(true, Ordering::SeqCst);
                    }
                })?;
        }
        eprintln!(
            "ROS 2 node {}{}{} on domain {}: tasks on {}, grasps on {}, errors on {} (Ctrl-C stops it; -v logs each task)",
            config.namespace.trim_end_matches('/'),
            if config.namespace.ends_with('/') { "" } else { "/" },
            config.name,
            config.domain_id,
            config.topics.task,
            config.topics.grasp,
            config.topics.diagnostics,
        );
        graspmolmo_ros2::run(&config, &predictor, proposer, stop).map_err(|e| match e {
            graspmolmo_ros2::Ros2Error::Predict(ie) => anyhow::Error::from(ie),
            other => bad("ros2", other.to_string()).into(),
        })?;
        eprintln!("stopped");
        Ok(0)
    }
}
