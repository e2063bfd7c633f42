//! The light base every other crate builds on, with no renderer, dataset format or web stack
//! in its dependencies: scene geometry with frame-named transforms (`geometry`, `vec3`), depth
//! images and point clouds (`cloud`), grasp points (`grasp_points`) and the Franka hand's
//! collision shape (`hand`), RGB images (`image`), drawing and charts (`raster`, `chart`), `.npy`
//! files (`npy`), the point syntax of Molmo and GraspMolmo answers (`points`), Molmo's tokenizer
//! (`tokenizer`), prompt templates and training tokens (`prompt`), the exact Molmo image
//! preprocessing (`preprocess`), Molmo's data formatter (`formatter`), atomic writes (`fsutil`),
//! folder locks between processes (`lock`),
//! content hashes (`hash`),
//! the seeded generator (`rng`), the built-in sample scene (`sample_scene`), the binaries' logging
//! setup (`logging`), and the errors of all of them (`error`).

pub mod chart;
pub mod cloud;
pub mod error;
pub mod formatter;
pub mod fsutil;
pub mod geometry;
pub mod grasp_points;
pub mod hand;
pub mod hash;
pub mod image;
pub mod lock;
pub mod logging;
pub mod npy;
pub mod points;
pub mod preprocess;
pub mod prompt;
pub mod raster;
pub mod rng;
pub mod sample_scene;
pub mod tokenizer;
pub mod vec3;

pub use cloud::{DepthImage, DepthOptions, PointCloud, RgbdFrame};
pub use error::DataError;
pub use geometry::{CameraFromGrasp, GripperGeometry, Intrinsics, Transform, WorldFromCamera};
pub use image::RgbImage;
pub use points::{parse_point, Point, PointParse};
pub use preprocess::{MolmoInputs, Processor, ProcessorConfig};
pub use prompt::{PromptTemplate, TrainingTokens};
pub use tokenizer::{MolmoTokenizer, SpecialTokens};

pub type Result<T> = std::result::Result<T, DataError>;
