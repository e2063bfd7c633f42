//! Episode logs in MCAP with Foxglove's well-known schemas (JSON encoding, `jsonschema` schemas):
//! `foxglove.RawImage` for RGB and depth, `foxglove.PointCloud`, `foxglove.FrameTransform` for
//! base / camera / TCP, `foxglove.SceneUpdate` for the candidate and chosen grasps,
//! `foxglove.Log` for plan events, and a JointState-like `graspmolmo.JointState` for the arm.
//! The file is written beside its final name and renamed when finished: a failed or killed run
//! leaves no partial MCAP under the requested name.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use base64::Engine;
use graspmolmo_core::RgbImage;
use nalgebra::{Isometry3, Point3};
use serde_json::{json, Value};

use crate::backend::RobotState;
use crate::{Result, RobotError};

/// Topics written, with their schema names.
pub const TOPICS: [(&str, &str); 8] = [
    ("/camera/rgb", "foxglove.RawImage"),
    ("/camera/depth", "foxglove.RawImage"),
    ("/scene/cloud", "foxglove.PointCloud"),
    ("/tf", "foxglove.FrameTransform"),
    ("/grasps", "foxglove.SceneUpdate"),
    ("/joint_states", "graspmolmo.JointState"),
    ("/events", "foxglove.Log"),
    ("/gripper", "graspmolmo.GripperState"),
];

fn schema(name: &str) -> Value {
    let time = json!({"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}});
    let vec3 = json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}});
    let quat = json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}});
    let pose = json!({"type": "object", "properties": {"position": vec3, "orientation": quat}});
    let props = match name {
        "foxglove.RawImage" => {
            json!({"timestamp": time, "frame_id": {"type": "string"}, "width": {"type": "integer"},
            "height": {"type": "integer"}, "encoding": {"type": "string"}, "step": {"type": "integer"},
            "data": {"type": "string", "contentEncoding": "base64"}})
        }
        "foxglove.PointCloud" => {
            json!({"timestamp": time, "frame_id": {"type": "string"}, "pose": pose,
            "point_stride": {"type": "integer"}, "fields": {"type": "array", "items": {"type": "object", "properties": {
                "name": {"type": "string"}, "offset": {"type": "integer"}, "type": {"type": "integer"}}}},
            "data": {"type": "string", "contentEncoding": "base64"}})
        }
        "foxglove.FrameTransform" => {
            json!({"timestamp": time, "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"}, "translation": vec3, "rotation": quat})
        }
        "foxglove.SceneUpdate" => {
            json!({"deletions": {"type": "array"}, "entities": {"type": "array", "items": {"type": "object"}}})
        }
        "foxglove.Log" => {
            json!({"timestamp": time, "level": {"type": "integer"}, "message": {"type": "string"},
            "name": {"type": "string"}, "file": {"type": "string"}, "line": {"type": "integer"}})
        }
        "graspmolmo.JointState" => {
            json!({"timestamp": time, "name": {"type": "array", "items": {"type": "string"}},
            "position": {"type": "array", "items": {"type": "number"}}, "velocity": {"type": "array", "items": {"type": "number"}},
            "commanded": {"type": "array", "items": {"type": "number"}}})
        }
        _ => {
            json!({"timestamp": time, "width": {"type": "number"}, "command": {"type": "string"}, "grasped": {"type": "boolean"}})
        }
    };
    json!({"title": name, "type": "object", "properties": props})
}

fn stamp(t_ns: u64) -> Value {
    json!({"sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000})
}

fn iso_json(t: &Isometry3<f64>) -> (Value, Value) {
    let p = t.translation.vector;
    let q = t.rotation.coords; // (x, y, z, w)
    (
        json!({"x": p.x, "y": p.y, "z": p.z}),
        json!({"x": q[0], "y": q[1], "z": q[2], "w": q[3]}),
    )
}

/// An MCAP episode being written.
pub struct EpisodeLog {
    path: PathBuf,
    tmp: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channels: HashMap<&'static str, u16>,
    seq: u32,
}

impl std::fmt::Debug for EpisodeLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "EpisodeLog({})", self.path.display())
    }
}

impl EpisodeLog {
    /// Starts `path` (its folder must exist; nothing is created elsewhere).
    pub fn create(path: &Path) -> Result<Self> {
        let bad = |why: String| RobotError::Log {
            path: path.to_path_buf(),
            why,
        };
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        if !dir.is_dir() {
            return Err(bad(format!("folder {} does not exist", dir.display())));
        }
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp = dir.join(format!(".{name}.{}.partial", std::process::id()));
        let file = File::create(&tmp).map_err(|e| bad(e.to_string()))?;
        let mut writer = mcap::Writer::new(BufWriter::new(file)).map_err(|e| bad(e.to_string()))?;
        let mut channels = HashMap::new();
        for (topic, schema_name) in TOPICS {
            let data = serde_json::to_vec(&schema(schema_name)).map_err(|e| bad(e.to_string()))?;
            let sid = writer
                .add_schema(schema_name, "jsonschema", &data)
                .map_err(|e| bad(e.to_string()))?;
            let cid = writer
                .add_channel(sid, topic, "json", &BTreeMap::new())
                .map_err(|e| bad(e.to_string()))?;
            channels.insert(topic, cid);
        }
        Ok(Self {
            path: path.to_path_buf(),
            tmp,
            writer: Some(writer),
            channels,
            seq: 0,
        })
    }

    fn write(&mut self, topic: &'static str, t_ns: u64, msg: &Value) -> Result<()> {
        let path = self.path.clone();
        let bad = |why: String| RobotError::Log {
            path: path.clone(),
            why,
        };
        let data = serde_json::to_vec(msg).map_err(|e| bad(e.to_string()))?;
        let channel_id = *self
            .channels
            .get(topic)
            .ok_or_else(|| bad(format!("no channel {topic}")))?;
        self.seq += 1;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.seq,
            log_time: t_ns,
            publish_time: t_ns,
        };
        self.writer
            .as_mut()
            .ok_or_else(|| bad("already finished".into()))?
            .write_to_known_channel(&header, &data)
            .map_err(|e| bad(e.to_string()))
    }

    pub fn rgb(&mut self, t_ns: u64, frame: &str, img: &RgbImage) -> Result<()> {
        let data = base64::engine::general_purpose::STANDARD.encode(&img.data);
        self.write(
            "/camera/rgb",
            t_ns,
            &json!({"timestamp": stamp(t_ns), "frame_id": frame, "width": img.width,
            "height": img.height, "encoding": "rgb8", "step": img.width * 3, "data": data}),
        )
    }

    /// Depth in metres as `32FC1`.
    pub fn depth(
        &mut self,
        t_ns: u64,
        frame: &str,
        width: usize,
        height: usize,
        metres: &[f32],
    ) -> Result<()> {
        let bytes: Vec<u8> = metres.iter().flat_map(|v| v.to_le_bytes()).collect();
        let data = base64::engine::general_purpose::STANDARD.encode(&bytes);
        self.write(
            "/camera/depth",
            t_ns,
            &json!({"timestamp": stamp(t_ns), "frame_id": frame, "width": width,
            "height": height, "encoding": "32FC1", "step": width * 4, "data": data}),
        )
    }

    pub fn cloud(&mut self, t_ns: u64, frame: &str, points: &[[f64; 3]]) -> Result<()> {
        let bytes: Vec<u8> = points
            .iter()
            .flat_map(|p| p.iter().flat_map(|v| (*v as f32).to_le_bytes()))
            .collect();
        let data = base64::engine::general_purpose::STANDARD.encode(&bytes);
        let (position, orientation) = iso_json(&Isometry3::identity());
        self.write("/scene/cloud", t_ns, &json!({"timestamp": stamp(t_ns), "frame_id": frame,
            "pose": {"position": position, "orientation": orientation}, "point_stride": 12,
            "fields": [{"name": "x", "offset": 0, "type": 7}, {"name": "y", "offset": 4, "type": 7}, {"name": "z", "offset": 8, "type": 7}],
            "data": data}))
    }

    pub fn transform(
        &mut self,
        t_ns: u64,
        parent: &str,
        child: &str,
        t: &Isometry3<f64>,
    ) -> Result<()> {
        let (translation, rotation) = iso_json(t);
        self.write(
            "/tf",
            t_ns,
            &json!({"timestamp": stamp(t_ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": translation, "rotation": rotation}),
        )
    }

    /// Candidate grasps as thin finger "U"s (the chosen one thick and green), in `frame`.
    pub fn grasps(
        &mut self,
        t_ns: u64,
        frame: &str,
        grasps: &[Isometry3<f64>],
        chosen: Option<usize>,
    ) -> Result<()> {
        let u = [
            [0.041, 0.0, 0.112],
            [0.041, 0.0, 0.066],
            [-0.041, 0.0, 0.066],
            [-0.041, 0.0, 0.112],
        ];
        let mut entities = Vec::with_capacity(grasps.len());
        for (i, g) in grasps.iter().enumerate() {
            let pts: Vec<Value> = u
                .iter()
                .map(|p| {
                    let q = g * Point3::new(p[0], p[1], p[2]);
                    json!({"x": q.x, "y": q.y, "z": q.z})
                })
                .collect();
            let is_chosen = Some(i) == chosen;
            let (position, orientation) = iso_json(&Isometry3::identity());
            entities.push(json!({"timestamp": stamp(t_ns), "frame_id": frame, "id": format!("grasp-{i}"),
                "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": false, "metadata": [{"key": "chosen", "value": is_chosen.to_string()}],
                "lines": [{"type": 0, "pose": {"position": position, "orientation": orientation}, "thickness": if is_chosen { 4.0 } else { 1.0 },
                    "scale_invariant": true, "points": pts,
                    "color": if is_chosen { json!({"r": 0.1, "g": 0.9, "b": 0.2, "a": 1.0}) } else { json!({"r": 0.95, "g": 0.8, "b": 0.1, "a": 0.6}) },
                    "colors": [], "indices": []}]}));
        }
        self.write(
            "/grasps",
            t_ns,
            &json!({"deletions": [], "entities": entities}),
        )
    }

    /// One control tick: measured `position`/`velocity` (what the arm did) and the
    /// `commanded` position the controller was tracking.
    pub fn joints(&mut self, t_ns: u64, state: &RobotState) -> Result<()> {
        let names: Vec<String> = (1..=7).map(|i| format!("fr3_joint{i}")).collect();
        self.write(
            "/joint_states",
            t_ns,
            &json!({"timestamp": stamp(t_ns), "name": names,
            "position": state.joints, "velocity": state.velocities, "commanded": state.commanded}),
        )
    }

    pub fn gripper(&mut self, t_ns: u64, width: f64, command: &str, grasped: bool) -> Result<()> {
        self.write("/gripper", t_ns, &json!({"timestamp": stamp(t_ns), "width": width, "command": command, "grasped": grasped}))
    }

    /// A `foxglove.Log` line (level 2 = info, 4 = error).
    pub fn event(&mut self, t_ns: u64, level: u8, message: &str) -> Result<()> {
        self.write(
            "/events",
            t_ns,
            &json!({"timestamp": stamp(t_ns), "level": level, "message": message,
            "name": "graspmolmo", "file": "", "line": 0}),
        )
    }

    /// Closes the file and moves it to its name.
    pub fn finish(mut self) -> Result<PathBuf> {
        let path = self.path.clone();
        let bad = |why: String| RobotError::Log {
            path: path.clone(),
            why,
        };
        let mut w = self
            .writer
            .take()
            .ok_or_else(|| bad("already finished".into()))?;
        w.finish().map_err(|e| bad(e.to_string()))?;
        let buf = w.into_inner();
        let file = buf.into_inner().map_err(|e| bad(e.to_string()))?;
        file.sync_all().map_err(|e| bad(e.to_string()))?;
        std::fs::rename(&self.tmp, &self.path).map_err(|e| bad(e.to_string()))?;
        Ok(self.path.clone())
    }
}

impl Drop for EpisodeLog {
    fn drop(&mut self) {
        if self.writer.is_some() {
            // Not finished: leave nothing behind.
            self.writer = None;
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}
