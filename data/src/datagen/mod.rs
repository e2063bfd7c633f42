//! PRISM data generation (`docs/design/graspmolmo-pipeline.md` §5): the built-in procedural asset set
//! with named parts and grasp descriptions ([`assets`], on [`mesh`]), our antipodal grasp sampler
//! checked against the Franka hand ([`antipodal`]), the processed asset library in ACRONYM's
//! format ([`acronym`]) and its reader ([`library`]), scene composition with the view rules ([`scene`]), headless rendering
//! ([`render`]) into observation HDF5s ([`obs`]), the tasks and match sets ([`tasks`]), LLM task
//! matching ([`llm`]) and the whole run
//! with packaging into the Hugging Face layout ([`pipeline`]).

pub mod acronym;
pub mod antipodal;
pub mod assets;
pub mod library;
pub mod llm;
pub mod mesh;
pub mod obs;
pub mod pipeline;
pub mod render;
pub mod scene;
pub mod tasks;
