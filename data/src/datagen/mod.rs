//! PRISM data generation (`design/graspmolmo-pipeline.md` §5), its first stages: the built-in
//! procedural asset set with named parts and grasp descriptions ([`assets`], on [`mesh`]), our
//! antipodal grasp sampler checked against the Franka hand ([`antipodal`]), and the processed
//! asset library in ACRONYM's format with grasp points and annotations ([`acronym`]). Scene
//! composition, rendering, task matching and packaging build on these.

pub mod acronym;
pub mod antipodal;
pub mod assets;
pub mod llm;
pub mod mesh;
pub mod obs;
pub mod pipeline;
pub mod render;
pub mod scene;
