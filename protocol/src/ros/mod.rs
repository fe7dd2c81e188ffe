//! The ROS 2 messages PrefView publishes and records, as serde structs that
//! encode to CDR exactly as a ROS 2 node would (`sensor_msgs/msg/Image`,
//! `CameraInfo`, `JointState`, `geometry_msgs/msg/PoseStamped`,
//! `tf2_msgs/msg/TFMessage`), with their full `.msg` definitions in the form
//! MCAP's `ros2msg` schema encoding and rosbag2 use (the message, then each
//! dependency after a `MSG: pkg/Type` separator). [`scene`] adds the
//! visualization messages (markers, point clouds) of the live view.
//!
//! Field order and types follow the ROS 2 (Humble/Jazzy) interface files; a
//! change here is a wire change.

mod scene;

use serde::{Deserialize, Serialize};

pub use scene::{
    ColorRgba, CompressedImage, ImageMarker, Marker, MarkerArray, MeshFile, PointCloud2,
    PointField, RosDuration, UvCoordinate,
};

use crate::{CameraIntrinsics, Image, Pose};

/// The camera's optical frame (REP 103: z forward, x right, y down).
pub const CAMERA_FRAME: &str = "camera_color_optical_frame";
/// The world frame of the arm.
pub const WORLD_FRAME: &str = "base_link";
/// realsense2_camera 4.x default topics.
pub const IMAGE_TOPIC: &str = "/camera/camera/color/image_raw";
pub const CAMERA_INFO_TOPIC: &str = "/camera/camera/color/camera_info";
/// ROI masks (mono8, 255 inside), aligned with the colour image.
pub const ROI_MASK_TOPIC: &str = "/camera/camera/color/roi_mask";
/// The ROI mask's outline as an `ImageMarker` on the colour image (the overlay Foxglove draws).
pub const ROI_OUTLINE_TOPIC: &str = "/camera/camera/color/roi_outline";
pub const JOINT_STATES_TOPIC: &str = "/joint_states";
pub const TF_TOPIC: &str = "/tf";
/// `world_from_camera` of each capture as a `PoseStamped`.
pub const CAMERA_POSE_TOPIC: &str = "/prefview/camera_pose";

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Default, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

/// Nanoseconds since the Unix epoch (the system clock ROS 2 stamps with).
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl Time {
    /// The system clock now.
    pub fn now() -> Self {
        Self::from_ns(now_ns())
    }

    /// From nanoseconds since the Unix epoch.
    pub fn from_ns(ns: u64) -> Self {
        Self {
            sec: (ns / 1_000_000_000) as i32,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }

    /// Nanoseconds since the Unix epoch.
    pub fn as_ns(&self) -> u64 {
        self.sec.max(0) as u64 * 1_000_000_000 + self.nanosec as u64
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/msg/Image`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RosImage {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

impl RosImage {
    /// A protocol image (rgb8 or mono8) as a ROS message.
    pub fn from_image(image: &Image, header: Header) -> Self {
        Self {
            header,
            height: image.height,
            width: image.width,
            encoding: image.encoding.ros_name().to_string(),
            is_bigendian: 0,
            step: image.step,
            data: image.data.to_vec(),
        }
    }
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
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

impl CameraInfo {
    /// An undistorted pinhole camera (the simulated D435i; a rectified stream).
    pub fn pinhole(k: &CameraIntrinsics, header: Header) -> Self {
        Self {
            header,
            height: k.height,
            width: k.width,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        }
    }

    /// The intrinsics back (ignoring distortion).
    pub fn intrinsics(&self) -> CameraIntrinsics {
        CameraIntrinsics {
            width: self.width,
            height: self.height,
            fx: self.k[0],
            fy: self.k[4],
            cx: self.k[2],
            cy: self.k[5],
        }
    }
}

/// `sensor_msgs/msg/JointState`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

/// `geometry_msgs/msg/Point` / `Vector3` (same layout).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RosPose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

impl RosPose {
    /// At the origin, unrotated.
    pub const IDENTITY: Self = Self {
        position: Vector3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        },
        orientation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        },
    };
}

impl Default for RosPose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl From<&Pose> for RosPose {
    fn from(p: &Pose) -> Self {
        let [x, y, z] = p.translation;
        let [qx, qy, qz, qw] = p.rotation_xyzw;
        Self {
            position: Vector3 { x, y, z },
            orientation: Quaternion {
                x: qx,
                y: qy,
                z: qz,
                w: qw,
            },
        }
    }
}

impl From<&RosPose> for Pose {
    fn from(p: &RosPose) -> Self {
        let o = p.orientation;
        Pose {
            translation: [p.position.x, p.position.y, p.position.z],
            rotation_xyzw: [o.x, o.y, o.z, o.w],
        }
    }
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: RosPose,
}

/// `geometry_msgs/msg/Transform`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/TransformStamped`: `header.frame_id` is the parent,
/// `child_frame_id` the child, so the transform is `parent_from_child`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `tf2_msgs/msg/TFMessage`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

impl TfMessage {
    /// One transform `parent_from_child`.
    pub fn single(stamp: Time, parent: &str, child: &str, parent_from_child: &Pose) -> Self {
        let p = RosPose::from(parent_from_child);
        Self {
            transforms: vec![TransformStamped {
                header: Header {
                    stamp,
                    frame_id: parent.into(),
                },
                child_frame_id: child.into(),
                transform: Transform {
                    translation: p.position,
                    rotation: p.orientation,
                },
            }],
        }
    }
}

/// A ROS 2 message type: its name and full definition.
pub trait RosMessage: Serialize + for<'de> Deserialize<'de> {
    /// `pkg/msg/Type`.
    const NAME: &'static str;
    /// The `.msg` text followed by every dependency (`ros2msg` schema data).
    fn definition() -> String;
}

const SEPARATOR: &str =
    "================================================================================\n";

pub(crate) fn with_deps(main: &str, deps: &[(&str, &str)]) -> String {
    let mut s = main.to_string();
    for (name, text) in deps {
        s.push_str(SEPARATOR);
        s.push_str("MSG: ");
        s.push_str(name);
        s.push('\n');
        s.push_str(text);
    }
    s
}

const TIME_MSG: &str = "int32 sec\nuint32 nanosec\n";
const HEADER_MSG: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
pub(crate) const POINT_MSG: &str = "float64 x\nfloat64 y\nfloat64 z\n";
pub(crate) const QUATERNION_MSG: &str = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";
pub(crate) const POSE_MSG: &str = "Point position\nQuaternion orientation\n";
const TRANSFORM_MSG: &str = "Vector3 translation\nQuaternion rotation\n";
pub(crate) const HEADER_DEPS: [(&str, &str); 2] = [
    ("std_msgs/Header", HEADER_MSG),
    ("builtin_interfaces/Time", TIME_MSG),
];

impl RosMessage for RosImage {
    const NAME: &'static str = "sensor_msgs/msg/Image";
    fn definition() -> String {
        with_deps(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
            &HEADER_DEPS,
        )
    }
}

impl RosMessage for CameraInfo {
    const NAME: &'static str = "sensor_msgs/msg/CameraInfo";
    fn definition() -> String {
        let mut deps = HEADER_DEPS.to_vec();
        deps.push((
            "sensor_msgs/RegionOfInterest",
            "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
        ));
        with_deps(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n",
            &deps,
        )
    }
}

impl RosMessage for JointState {
    const NAME: &'static str = "sensor_msgs/msg/JointState";
    fn definition() -> String {
        with_deps(
            "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
            &HEADER_DEPS,
        )
    }
}

impl RosMessage for PoseStamped {
    const NAME: &'static str = "geometry_msgs/msg/PoseStamped";
    fn definition() -> String {
        let mut deps = HEADER_DEPS.to_vec();
        deps.extend([
            ("geometry_msgs/Pose", POSE_MSG),
            ("geometry_msgs/Point", POINT_MSG),
            ("geometry_msgs/Quaternion", QUATERNION_MSG),
        ]);
        with_deps("std_msgs/Header header\nPose pose\n", &deps)
    }
}

impl RosMessage for TfMessage {
    const NAME: &'static str = "tf2_msgs/msg/TFMessage";
    fn definition() -> String {
        let mut deps = vec![(
            "geometry_msgs/TransformStamped",
            "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
        )];
        deps.extend(HEADER_DEPS);
        deps.extend([
            ("geometry_msgs/Transform", TRANSFORM_MSG),
            ("geometry_msgs/Vector3", POINT_MSG),
            ("geometry_msgs/Quaternion", QUATERNION_MSG),
        ]);
        with_deps("geometry_msgs/TransformStamped[] transforms\n", &deps)
    }
}

/// The CDR encapsulation header of little-endian plain CDR (`CDR_LE`).
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// A message as ROS 2 puts it on the wire and in bags: the 4-byte
/// encapsulation header, then little-endian CDR.
pub fn to_cdr<M: Serialize>(msg: &M) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(&CDR_LE_HEADER);
    cdr_encoding::to_writer::<M, byteorder::LittleEndian, _>(&mut out, msg)
        .expect("CDR encoding of a plain struct into memory cannot fail");
    out
}

/// `sensor_msgs/msg/Image` of a protocol image as CDR, copying the pixels
/// once (the same bytes as `to_cdr(&RosImage::from_image(..))`).
pub fn image_to_cdr(image: &Image, header: Header) -> Vec<u8> {
    let head = RosImage {
        header,
        height: image.height,
        width: image.width,
        encoding: image.encoding.ros_name().to_string(),
        is_bigendian: 0,
        step: image.step,
        data: vec![],
    };
    let mut out = Vec::with_capacity(64 + image.data.len());
    out.extend_from_slice(&CDR_LE_HEADER);
    cdr_encoding::to_writer::<_, byteorder::LittleEndian, _>(&mut out, &head)
        .expect("CDR encoding into memory cannot fail");
    // `data` is the last field: its sequence length (u32, already aligned) ends the bytes.
    let n = out.len();
    out[n - 4..].copy_from_slice(&(image.data.len() as u32).to_le_bytes());
    out.extend_from_slice(&image.data);
    out
}

/// Why a CDR payload could not be read.
#[derive(Debug, thiserror::Error)]
pub enum CdrError {
    #[error("{ty}: payload of {len} bytes is shorter than the 4-byte CDR encapsulation header")]
    Short { ty: &'static str, len: usize },
    #[error("{ty}: encapsulation {header:02x?} is not little-endian plain CDR (00 01 00 00)")]
    Encapsulation { ty: &'static str, header: [u8; 4] },
    #[error("{ty}: {reason}")]
    Body { ty: &'static str, reason: String },
}

/// Reads a message written by [`to_cdr`] (or any ROS 2 node using CDR_LE).
pub fn from_cdr<M: RosMessage>(bytes: &[u8]) -> Result<M, CdrError> {
    if bytes.len() < 4 {
        return Err(CdrError::Short {
            ty: M::NAME,
            len: bytes.len(),
        });
    }
    let header = [bytes[0], bytes[1], bytes[2], bytes[3]];
    if header[..2] != CDR_LE_HEADER[..2] {
        return Err(CdrError::Encapsulation {
            ty: M::NAME,
            header,
        });
    }
    cdr_encoding::from_bytes::<M, byteorder::LittleEndian>(&bytes[4..])
        .map(|(m, _)| m)
        .map_err(|e| CdrError::Body {
            ty: M::NAME,
            reason: e.to_string(),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_layout_is_ros_cdr() {
        // sec=1, nanosec=2, frame_id "ab": 4 + 4 + (4 + 3) bytes, after the encapsulation header.
        let h = Header {
            stamp: Time { sec: 1, nanosec: 2 },
            frame_id: "ab".into(),
        };
        let b = to_cdr(&h);
        assert_eq!(
            b,
            [0, 1, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 3, 0, 0, 0, b'a', b'b', 0]
        );
    }

    #[test]
    fn doubles_align_to_eight_after_the_encapsulation_header() {
        // JointState: header (stamp 8 + frame_id "x" 4+2 = 14 bytes) then string[] (count at 16).
        let js = JointState {
            header: Header {
                stamp: Time::default(),
                frame_id: "x".into(),
            },
            name: vec![],
            position: vec![1.5],
            velocity: vec![],
            effort: vec![],
        };
        let b = to_cdr(&js);
        let body = &b[4..];
        // 14 → pad to 16: name count 0; 20: position count 1; pad to 24: 1.5.
        assert_eq!(&body[16..20], &0u32.to_le_bytes());
        assert_eq!(&body[20..24], &1u32.to_le_bytes());
        assert_eq!(&body[24..32], &1.5f64.to_le_bytes());
        let back: JointState = from_cdr(&b).unwrap();
        assert_eq!(back, js);
    }

    #[test]
    fn image_round_trips_and_bad_payloads_name_the_type() {
        let img = RosImage {
            header: Header::default(),
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 9,
            data: (0..18).collect(),
        };
        let b = to_cdr(&img);
        assert_eq!(from_cdr::<RosImage>(&b).unwrap(), img);
        let e = from_cdr::<RosImage>(&b[..10]).unwrap_err().to_string();
        assert!(e.contains("sensor_msgs/msg/Image"), "{e}");
        let e = from_cdr::<RosImage>(&[0, 7, 0, 0, 1])
            .unwrap_err()
            .to_string();
        assert!(e.contains("not little-endian plain CDR"), "{e}");
    }

    #[test]
    fn image_to_cdr_is_the_serde_encoding_with_one_copy() {
        for (w, h) in [(3, 2), (5, 1), (4, 4)] {
            let layout = crate::ImageLayout::packed(w, h, crate::Encoding::Rgb8);
            let img = Image::new(
                layout,
                (0..layout.len()).map(|i| i as u8).collect::<Vec<_>>(),
            )
            .unwrap();
            let header = Header {
                stamp: Time { sec: 7, nanosec: 9 },
                frame_id: "f".repeat(w as usize),
            };
            assert_eq!(
                image_to_cdr(&img, header.clone()),
                to_cdr(&RosImage::from_image(&img, header))
            );
        }
    }

    #[test]
    fn definitions_name_every_dependency_once() {
        let d = TfMessage::definition();
        for dep in [
            "MSG: geometry_msgs/TransformStamped",
            "MSG: std_msgs/Header",
            "MSG: builtin_interfaces/Time",
            "MSG: geometry_msgs/Transform\n",
            "MSG: geometry_msgs/Vector3",
            "MSG: geometry_msgs/Quaternion",
        ] {
            assert_eq!(d.matches(dep).count(), 1, "{dep} in\n{d}");
        }
        assert!(CameraInfo::definition().contains("float64[12] p"));
    }
}
