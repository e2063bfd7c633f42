//! GraspMolmo as a ROS 2 node, in pure Rust (ros2-client on RustDDS: nothing of ROS is needed to
//! build or run it). This crate owns the ROS 2 interface: the standard messages as serde types
//! (`msgs`), their conversion to and from the predictor's types (`convert`), pairing the camera's
//! messages into frames by stamp (`sync`), the node itself, its topics, QoS and answering loop
//! (`node`), and its errors (`error`). The model and the matcher are graspmolmo-predict's; the
//! `graspmolmo ros2` command (graspmolmo-infer) loads them and calls [`node::run`].
//! docs/ros2.md is the user's page.

#[cfg(not(any(feature = "jazzy", feature = "humble")))]
compile_error!("graspmolmo-ros2 needs a ROS 2 distribution feature: jazzy (the default) or humble");

pub mod convert;
pub mod error;
pub mod msgs;
pub mod node;
pub mod sync;

pub use error::Ros2Error;
pub use node::{domain_id_from_env, run, CandidatesFrom, NodeConfig, Remap, Topics};
