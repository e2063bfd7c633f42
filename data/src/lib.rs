//! Everything that is data before it is a tensor: the Molmo tokenizer and prompt templates, the
//! exact Molmo image preprocessing (TF antialiased resize, tiling, crops, patches, masks, image
//! token layout), the point syntax of Molmo/GraspMolmo answers, scene geometry and grasp points,
//! the readers of the released datasets (PRISM, TaskGrasp-Image, PixMo), and PRISM data
//! generation (`datagen`: assets, scenes, rendering, observation files, task matching), and
//! drawing on images (`raster`) with the charts made of it (`chart`), and the binaries' logging
//! setup (`logging`).

pub mod chart;
pub mod cloud;
pub mod datagen;
pub mod datasets;
pub mod error;
pub mod formatter;
pub mod fsutil;
pub mod geometry;
pub mod grasp_points;
pub mod hand;
pub mod image;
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
