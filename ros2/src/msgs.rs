//! The ROS 2 standard messages the node reads and writes, as serde types whose field order is the
//! `.msg` definitions' (ros2/common_interfaces 5.3 for Jazzy, 4.x for Humble), so that
//! ros2-client's CDR encoding of them is the wire format rclpy and rclcpp speak. One module per
//! ROS package, named as in ROS; [`TYPE_NAMES`] lists each with its ROS type name. Only
//! `visualization_msgs/Marker` differs between the distributions (Iron added the texture and
//! mesh-file fields), so it alone follows the `jazzy` feature (off: Humble's layout).

use serde::{Deserialize, Serialize};

/// `builtin_interfaces`.
pub mod builtin_interfaces {
    use super::*;

    /// `builtin_interfaces/Time`: seconds and nanoseconds since the epoch (or of the sim clock).
    #[derive(
        Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize,
    )]
    pub struct Time {
        pub sec: i32,
        pub nanosec: u32,
    }

    impl Time {
        /// Seconds as a float (for differences of stamps).
        pub fn as_secs_f64(&self) -> f64 {
            self.sec as f64 + self.nanosec as f64 * 1e-9
        }

        /// The system clock now.
        pub fn now() -> Self {
            let d = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap_or_default();
            Self {
                sec: d.as_secs().min(i32::MAX as u64) as i32,
                nanosec: d.subsec_nanos(),
            }
        }
    }

    /// `builtin_interfaces/Duration`.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
    pub struct Duration {
        pub sec: i32,
        pub nanosec: u32,
    }
}

/// `std_msgs`.
pub mod std_msgs {
    use super::*;

    /// `std_msgs/Header`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct Header {
        pub stamp: builtin_interfaces::Time,
        pub frame_id: std::string::String,
    }

    /// `std_msgs/String`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct String {
        pub data: std::string::String,
    }

    /// `std_msgs/ColorRGBA` (0-1 floats).
    #[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
    pub struct ColorRGBA {
        pub r: f32,
        pub g: f32,
        pub b: f32,
        pub a: f32,
    }
}

/// `sensor_msgs`.
pub mod sensor_msgs {
    use super::*;

    /// `sensor_msgs/Image`: `height` rows of `step` bytes each.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct Image {
        pub header: std_msgs::Header,
        pub height: u32,
        pub width: u32,
        pub encoding: String,
        pub is_bigendian: u8,
        pub step: u32,
        pub data: Vec<u8>,
    }

    /// `sensor_msgs/RegionOfInterest`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct RegionOfInterest {
        pub x_offset: u32,
        pub y_offset: u32,
        pub height: u32,
        pub width: u32,
        pub do_rectify: bool,
    }

    /// `sensor_msgs/CameraInfo` (`k`, `r` and `p` row-major).
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct CameraInfo {
        pub header: std_msgs::Header,
        pub height: u32,
        pub width: u32,
        pub distortion_model: String,
        pub d: Vec<f64>,
        pub k: [f64; 9],
        pub r: [f64; 9],
        pub p: [f64; 12],
        pub binning_x: u32,
        pub binning_y: u32,
        pub roi: RegionOfInterest,
    }

    /// `sensor_msgs/CompressedImage` (inside Jazzy's `Marker`).
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct CompressedImage {
        pub header: std_msgs::Header,
        pub format: String,
        pub data: Vec<u8>,
    }
}

/// `geometry_msgs`.
pub mod geometry_msgs {
    use super::*;

    /// `geometry_msgs/Point`.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
    pub struct Point {
        pub x: f64,
        pub y: f64,
        pub z: f64,
    }

    /// `geometry_msgs/Vector3`.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
    pub struct Vector3 {
        pub x: f64,
        pub y: f64,
        pub z: f64,
    }

    /// `geometry_msgs/Quaternion` (x, y, z, w).
    #[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
    pub struct Quaternion {
        pub x: f64,
        pub y: f64,
        pub z: f64,
        pub w: f64,
    }

    impl Default for Quaternion {
        fn default() -> Self {
            Self {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            }
        }
    }

    /// `geometry_msgs/Pose`.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
    pub struct Pose {
        pub position: Point,
        pub orientation: Quaternion,
    }

    /// `geometry_msgs/PoseStamped`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct PoseStamped {
        pub header: std_msgs::Header,
        pub pose: Pose,
    }

    /// `geometry_msgs/PoseArray`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct PoseArray {
        pub header: std_msgs::Header,
        pub poses: Vec<Pose>,
    }
}

/// `visualization_msgs`.
pub mod visualization_msgs {
    use super::*;

    /// `Marker.type`: a line through `points`.
    pub const LINE_STRIP: i32 = 4;
    /// `Marker.type`: text facing the viewer at `pose`.
    pub const TEXT_VIEW_FACING: i32 = 9;
    /// `Marker.action`: add or replace.
    pub const ADD: i32 = 0;
    /// `Marker.action`: delete every marker (RViz clears the display's markers).
    pub const DELETEALL: i32 = 3;

    /// `visualization_msgs/UVCoordinate` (Iron and later).
    #[cfg(feature = "jazzy")]
    #[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
    pub struct UVCoordinate {
        pub u: f32,
        pub v: f32,
    }

    /// `visualization_msgs/MeshFile` (Iron and later).
    #[cfg(feature = "jazzy")]
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct MeshFile {
        pub filename: String,
        pub data: Vec<u8>,
    }

    /// `visualization_msgs/Marker`, Jazzy's definition (Humble's without `texture_resource`,
    /// `texture`, `uv_coordinates` and `mesh_file`, under `--features humble`).
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct Marker {
        pub header: std_msgs::Header,
        pub ns: String,
        pub id: i32,
        #[serde(rename = "type")]
        pub kind: i32,
        pub action: i32,
        pub pose: geometry_msgs::Pose,
        pub scale: geometry_msgs::Vector3,
        pub color: std_msgs::ColorRGBA,
        pub lifetime: builtin_interfaces::Duration,
        pub frame_locked: bool,
        pub points: Vec<geometry_msgs::Point>,
        pub colors: Vec<std_msgs::ColorRGBA>,
        #[cfg(feature = "jazzy")]
        pub texture_resource: String,
        #[cfg(feature = "jazzy")]
        pub texture: sensor_msgs::CompressedImage,
        #[cfg(feature = "jazzy")]
        pub uv_coordinates: Vec<UVCoordinate>,
        pub text: String,
        pub mesh_resource: String,
        #[cfg(feature = "jazzy")]
        pub mesh_file: MeshFile,
        pub mesh_use_embedded_materials: bool,
    }

    /// `visualization_msgs/MarkerArray`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct MarkerArray {
        pub markers: Vec<Marker>,
    }
}

/// `diagnostic_msgs`.
pub mod diagnostic_msgs {
    use super::*;

    /// `DiagnosticStatus.level`.
    pub const OK: u8 = 0;
    pub const WARN: u8 = 1;
    pub const ERROR: u8 = 2;

    /// `diagnostic_msgs/KeyValue`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct KeyValue {
        pub key: String,
        pub value: String,
    }

    /// `diagnostic_msgs/DiagnosticStatus`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct DiagnosticStatus {
        pub level: u8,
        pub name: String,
        pub message: String,
        pub hardware_id: String,
        pub values: Vec<KeyValue>,
    }

    /// `diagnostic_msgs/DiagnosticArray`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct DiagnosticArray {
        pub header: std_msgs::Header,
        pub status: Vec<DiagnosticStatus>,
    }
}
