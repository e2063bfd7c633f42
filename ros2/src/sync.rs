//! Pairing the camera's messages into frames by stamp (approximate time): the last few colour
//! images, depth images, camera infos and candidate sets are kept, and a task is answered on the
//! newest colour image that has a depth image, a camera info and (when the candidates come on a
//! topic) a candidate set each within the tolerance of its stamp. When none has, the error says
//! what is missing for the newest colour image, naming the topic.

use std::collections::VecDeque;

use crate::msgs::builtin_interfaces::Time;
use crate::msgs::geometry_msgs::PoseArray;
use crate::msgs::sensor_msgs::{CameraInfo, Image};
use crate::msgs::std_msgs::Header;

/// Messages kept per input (a few frames of a 30 Hz camera: the depth image of a colour image
/// arrives within this many of it).
pub const KEEP: usize = 8;

/// The topics the messages came on, for the errors.
#[derive(Debug, Clone)]
pub struct SyncTopics {
    pub rgb: String,
    pub depth: String,
    pub camera_info: String,
    pub candidates: String,
}

/// A complete frame: the messages paired with the colour image.
#[derive(Debug, Clone)]
pub struct SyncedFrame {
    pub rgb: Image,
    pub depth: Image,
    pub info: CameraInfo,
    pub candidates: Option<PoseArray>,
}

/// The recent messages of each input.
#[derive(Debug)]
pub struct FrameSync {
    topics: SyncTopics,
    rgb: VecDeque<Image>,
    depth: VecDeque<Image>,
    info: VecDeque<CameraInfo>,
    candidates: VecDeque<PoseArray>,
}

fn push<T>(q: &mut VecDeque<T>, m: T) {
    if q.len() == KEEP {
        q.pop_front();
    }
    q.push_back(m);
}

fn dt(a: &Time, b: &Time) -> f64 {
    (a.as_secs_f64() - b.as_secs_f64()).abs()
}

/// The message of `q` nearest in stamp to `t`, when within `tolerance` seconds.
fn nearest<'a, T>(
    q: &'a VecDeque<T>,
    header: impl Fn(&T) -> &Header,
    t: &Time,
    tolerance: f64,
) -> Option<&'a T> {
    q.iter()
        .map(|m| (dt(&header(m).stamp, t), m))
        .filter(|(d, _)| *d <= tolerance)
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, m)| m)
}

fn stamp(t: &Time) -> String {
    format!("{}.{:09}", t.sec, t.nanosec)
}

impl FrameSync {
    pub fn new(topics: SyncTopics) -> Self {
        Self {
            topics,
            rgb: VecDeque::new(),
            depth: VecDeque::new(),
            info: VecDeque::new(),
            candidates: VecDeque::new(),
        }
    }

    pub fn push_rgb(&mut self, m: Image) {
        push(&mut self.rgb, m)
    }
    pub fn push_depth(&mut self, m: Image) {
        push(&mut self.depth, m)
    }
    pub fn push_info(&mut self, m: CameraInfo) {
        push(&mut self.info, m)
    }
    pub fn push_candidates(&mut self, m: PoseArray) {
        push(&mut self.candidates, m)
    }

    /// The newest complete frame (stamps within `tolerance` seconds of the colour image's), or
    /// what the newest colour image lacks.
    pub fn latest(&self, tolerance: f64, need_candidates: bool) -> Result<SyncedFrame, String> {
        let newest = self
            .rgb
            .back()
            .ok_or_else(|| format!("no colour image has come on {} yet", self.topics.rgb))?;
        for rgb in self.rgb.iter().rev() {
            let t = &rgb.header.stamp;
            let depth = nearest(&self.depth, |m| &m.header, t, tolerance);
            let info = nearest(&self.info, |m| &m.header, t, tolerance);
            let cands = nearest(&self.candidates, |m| &m.header, t, tolerance);
            if let (Some(depth), Some(info)) = (depth, info) {
                if need_candidates && cands.is_none() {
                    continue;
                }
                return Ok(SyncedFrame {
                    rgb: rgb.clone(),
                    depth: depth.clone(),
                    info: info.clone(),
                    candidates: cands.cloned(),
                });
            }
        }
        let t = &newest.header.stamp;
        let missing = |what: &str, topic: &str, newest_stamp: Option<&Time>| {
            format!(
                "no {what} on {topic} within {tolerance} s of the newest colour image (stamp {}; {})",
                stamp(t),
                match newest_stamp {
                    Some(s) => format!("the newest {what} has stamp {}", stamp(s)),
                    None => format!("no {what} has come yet"),
                }
            )
        };
        if nearest(&self.depth, |m| &m.header, t, tolerance).is_none() {
            return Err(missing(
                "depth image",
                &self.topics.depth,
                self.depth.back().map(|m| &m.header.stamp),
            ));
        }
        if nearest(&self.info, |m| &m.header, t, tolerance).is_none() {
            return Err(missing(
                "camera info",
                &self.topics.camera_info,
                self.info.back().map(|m| &m.header.stamp),
            ));
        }
        Err(missing(
            "candidate set",
            &self.topics.candidates,
            self.candidates.back().map(|m| &m.header.stamp),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(sec: i32, nanosec: u32) -> Header {
        Header {
            stamp: Time { sec, nanosec },
            frame_id: "cam".into(),
        }
    }
    fn image(sec: i32, nanosec: u32, width: u32) -> Image {
        Image {
            header: header(sec, nanosec),
            width,
            ..Default::default()
        }
    }
    fn info(sec: i32, nanosec: u32) -> CameraInfo {
        CameraInfo {
            header: header(sec, nanosec),
            ..Default::default()
        }
    }
    fn topics() -> SyncTopics {
        SyncTopics {
            rgb: "/rgb".into(),
            depth: "/depth".into(),
            camera_info: "/info".into(),
            candidates: "/cands".into(),
        }
    }

    #[test]
    fn the_newest_complete_frame_is_paired_within_the_tolerance() {
        let mut s = FrameSync::new(topics());
        assert!(s
            .latest(0.01, false)
            .unwrap_err()
            .contains("no colour image has come on /rgb"));
        s.push_rgb(image(10, 0, 1));
        let e = s.latest(0.01, false).unwrap_err();
        assert!(
            e.contains("no depth image on /depth") && e.contains("no depth image has come yet"),
            "{e}"
        );
        s.push_depth(image(10, 4_000_000, 2));
        let e = s.latest(0.01, false).unwrap_err();
        assert!(e.contains("no camera info on /info"), "{e}");
        s.push_info(info(10, 0));
        let f = s.latest(0.01, false).unwrap();
        assert_eq!((f.rgb.width, f.depth.width), (1, 2));
        // A newer colour image whose depth has not come: the older complete frame answers.
        s.push_rgb(image(11, 0, 3));
        assert_eq!(s.latest(0.01, false).unwrap().rgb.width, 1);
        // Its depth comes, nearer than another one; camera info 5 ms off is within 10 ms.
        s.push_depth(image(11, 20_000_000, 4));
        s.push_depth(image(11, 1_000_000, 5));
        s.push_info(info(11, 5_000_000));
        let f = s.latest(0.01, false).unwrap();
        assert_eq!((f.rgb.width, f.depth.width), (3, 5));
        // Candidates asked for and none within the tolerance of any colour image.
        let e = s.latest(0.01, true).unwrap_err();
        assert!(e.contains("no candidate set on /cands"), "{e}");
        s.push_candidates(PoseArray {
            header: header(10, 0),
            poses: vec![],
        });
        assert_eq!(s.latest(0.01, true).unwrap().rgb.width, 1);
    }

    #[test]
    fn only_the_last_messages_are_kept() {
        let mut s = FrameSync::new(topics());
        for i in 0..20 {
            s.push_rgb(image(i, 0, i as u32));
            s.push_depth(image(i, 0, i as u32));
            s.push_info(info(i, 0));
        }
        assert_eq!(s.rgb.len(), KEEP);
        assert_eq!(s.latest(0.0, false).unwrap().rgb.width, 19);
    }
}
