//! The recording's channels — topics, message encodings and schemas — and
//! the [`Tee`] that hands each recorded message on (the live view). The live
//! view and the recorder both read it; it imports neither.

use protocol::ros::{self, RosMessage};

use crate::markers as scene;

/// The session's own JSON channels.
pub const SESSION_TOPIC: &str = "/prefview/session";
pub const ACTION_TOPIC: &str = "/prefview/action";
pub const SEGMENT_TOPIC: &str = "/prefview/segment";
pub const RECONSTRUCTION_TOPIC: &str = "/prefview/reconstruction";
pub const PREFERENCE_TOPIC: &str = "/prefview/preference";
pub const ROUND_TOPIC: &str = "/prefview/round";
pub const REPORT_TOPIC: &str = "/prefview/report";
/// `/prefview/learning`: one round's scalars to plot (reward-model accuracy, PPO return).
pub const LEARNING_TOPIC: &str = "/prefview/learning";
/// The inspector's mask of one marked image, `sensor_msgs/Image` mono8.
pub const ROI_MARKS_TOPIC: &str = "/prefview/roi/marks";
/// The clicks behind it, JSON (`prefview.RoiClicks`).
pub const ROI_CLICKS_TOPIC: &str = "/prefview/roi/clicks";

fn json_schema(title: &str, required: &[(&str, &str)]) -> Vec<u8> {
    let props: serde_json::Map<String, serde_json::Value> = required
        .iter()
        .map(|(k, t)| (k.to_string(), serde_json::json!({ "type": t })))
        .collect();
    serde_json::to_vec(&serde_json::json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
        "required": required.iter().map(|(k, _)| k).collect::<Vec<_>>(),
    }))
    .expect("JSON")
}

fn json_channels() -> Vec<(&'static str, &'static str, Vec<u8>)> {
    vec![
        (
            SESSION_TOPIC,
            "prefview.Session",
            json_schema(
                "prefview.Session",
                &[
                    ("config", "object"),
                    ("description", "object"),
                    ("resumed", "boolean"),
                    ("version", "string"),
                ],
            ),
        ),
        (
            ACTION_TOPIC,
            "prefview.Action",
            json_schema(
                "prefview.Action",
                &[
                    ("index", "integer"),
                    ("round", "integer"),
                    ("meta", "object"),
                    ("has_roi_mask", "boolean"),
                ],
            ),
        ),
        (
            SEGMENT_TOPIC,
            "prefview.Segment",
            json_schema(
                "prefview.Segment",
                &[
                    ("id", "integer"),
                    ("round", "integer"),
                    ("viewpoints", "array"),
                    ("path_length_m", "number"),
                ],
            ),
        ),
        (
            RECONSTRUCTION_TOPIC,
            "prefview.Reconstruction",
            json_schema(
                "prefview.Reconstruction",
                &[
                    ("segment", "integer"),
                    ("backend", "string"),
                    ("model_path", "string"),
                    ("scores", "object"),
                ],
            ),
        ),
        (
            PREFERENCE_TOPIC,
            "prefview.Preference",
            json_schema(
                "prefview.Preference",
                &[("preference", "object"), ("poses", "object")],
            ),
        ),
        (
            ROUND_TOPIC,
            "prefview.Round",
            json_schema(
                "prefview.Round",
                &[
                    ("round", "integer"),
                    ("preferences", "integer"),
                    ("reward_train_accuracy", "number"),
                    ("ppo_returns", "array"),
                ],
            ),
        ),
        (
            LEARNING_TOPIC,
            "prefview.Learning",
            json_schema(
                "prefview.Learning",
                &[
                    ("round", "integer"),
                    ("reward_train_accuracy", "number"),
                    ("ppo_return", "number"),
                ],
            ),
        ),
        (
            ROI_CLICKS_TOPIC,
            "prefview.RoiClicks",
            json_schema(
                "prefview.RoiClicks",
                &[
                    ("viewpoint", "integer"),
                    ("clicks", "array"),
                    ("operator", "string"),
                    ("segmenter", "string"),
                ],
            ),
        ),
        (
            REPORT_TOPIC,
            "prefview.Report",
            json_schema(
                "prefview.Report",
                &[("scene", "string"), ("policies", "object")],
            ),
        ),
    ]
}

fn ros_channels() -> Vec<(&'static str, &'static str, String)> {
    vec![
        (
            ros::IMAGE_TOPIC,
            ros::RosImage::NAME,
            ros::RosImage::definition(),
        ),
        (
            ros::ROI_MASK_TOPIC,
            ros::RosImage::NAME,
            ros::RosImage::definition(),
        ),
        (
            ROI_MARKS_TOPIC,
            ros::RosImage::NAME,
            ros::RosImage::definition(),
        ),
        (
            ros::ROI_OUTLINE_TOPIC,
            ros::ImageMarker::NAME,
            ros::ImageMarker::definition(),
        ),
        (
            ros::CAMERA_INFO_TOPIC,
            ros::CameraInfo::NAME,
            ros::CameraInfo::definition(),
        ),
        (
            ros::JOINT_STATES_TOPIC,
            ros::JointState::NAME,
            ros::JointState::definition(),
        ),
        (
            ros::TF_TOPIC,
            ros::TfMessage::NAME,
            ros::TfMessage::definition(),
        ),
        (
            ros::CAMERA_POSE_TOPIC,
            ros::PoseStamped::NAME,
            ros::PoseStamped::definition(),
        ),
        (
            scene::VIEWPOINTS_TOPIC,
            ros::MarkerArray::NAME,
            ros::MarkerArray::definition(),
        ),
        (
            scene::ROI_TOPIC,
            ros::MarkerArray::NAME,
            ros::MarkerArray::definition(),
        ),
        (
            scene::CLOUD_TOPIC,
            ros::PointCloud2::NAME,
            ros::PointCloud2::definition(),
        ),
    ]
}

/// One channel of the recording and of the live view: its topic, message
/// encoding and schema.
#[derive(Debug, Clone)]
pub struct ChannelSpec {
    pub topic: &'static str,
    /// `cdr` (ROS 2 messages) or `json` (the session's records).
    pub message_encoding: &'static str,
    pub schema_name: &'static str,
    /// `ros2msg` or `jsonschema`.
    pub schema_encoding: &'static str,
    pub schema: Vec<u8>,
}

/// Every channel a live session writes, in the order the file declares them.
pub fn channels() -> Vec<ChannelSpec> {
    let ros = ros_channels()
        .into_iter()
        .map(|(topic, name, def)| ChannelSpec {
            topic,
            message_encoding: "cdr",
            schema_name: name,
            schema_encoding: "ros2msg",
            schema: def.into_bytes(),
        });
    let json = json_channels()
        .into_iter()
        .map(|(topic, name, schema)| ChannelSpec {
            topic,
            message_encoding: "json",
            schema_name: name,
            schema_encoding: "jsonschema",
            schema,
        });
    ros.chain(json).collect()
}

/// Where the recorder hands every message it writes, as written (the live
/// view implements it).
pub trait Tee: Send + Sync {
    fn publish(&self, topic: &str, log_time_ns: u64, data: &[u8]);
}
