//! The datasets and their generation: the readers of the released datasets (`datasets`: PRISM,
//! TaskGrasp-Image, PixMo) and PRISM data generation (`datagen`: assets, scenes, rendering,
//! observation files, task matching). The base they build on (geometry, images, tokenizer,
//! preprocessing, ...) is `graspmolmo-core`, re-exported here under the same paths, so
//! `graspmolmo_data::geometry` and `graspmolmo_core::geometry` are one module. Crates that need no
//! dataset or renderer (the model, the robot, the weights) depend on `graspmolmo-core` alone.

pub mod datagen;
pub mod datasets;

pub use graspmolmo_core::{
    chart, cloud, error, formatter, fsutil, geometry, grasp_points, hand, hash, image, lock,
    logging, npy, points, preprocess, prompt, raster, rng, sample_scene, tokenizer, vec3,
};
pub use graspmolmo_core::{
    parse_point, CameraFromGrasp, DataError, DepthImage, DepthOptions, GripperGeometry, Intrinsics,
    MolmoInputs, MolmoTokenizer, Point, PointCloud, PointParse, Processor, ProcessorConfig,
    PromptTemplate, Result, RgbImage, RgbdFrame, SpecialTokens, TrainingTokens, Transform,
    WorldFromCamera,
};
