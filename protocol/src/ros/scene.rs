//! The 3D scene messages a session publishes and records for Foxglove and
//! RViz: `visualization_msgs/msg/MarkerArray` (viewpoint frustums, the
//! segment's path, the regions of interest) and `sensor_msgs/msg/PointCloud2`
//! (a reconstruction's occupied voxels or Gaussian centres). Field order and
//! types follow the Humble/Jazzy interface files, as in the parent module.

use serde::{Deserialize, Serialize};

use super::{
    with_deps, Header, RosMessage, RosPose, Vector3, HEADER_DEPS, POINT_MSG, POSE_MSG,
    QUATERNION_MSG,
};

/// `std_msgs/msg/ColorRGBA`, components 0 to 1.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ColorRgba {
    pub r: f32,
    pub g: f32,
    pub b: f32,
    pub a: f32,
}

impl ColorRgba {
    pub const fn new(r: f32, g: f32, b: f32, a: f32) -> Self {
        Self { r, g, b, a }
    }
}

/// `builtin_interfaces/msg/Duration`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RosDuration {
    pub sec: i32,
    pub nanosec: u32,
}

/// `sensor_msgs/msg/CompressedImage` (a marker's texture; left empty here).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

/// `visualization_msgs/msg/UVCoordinate`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct UvCoordinate {
    pub u: f32,
    pub v: f32,
}

/// `visualization_msgs/msg/MeshFile`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MeshFile {
    pub filename: String,
    pub data: Vec<u8>,
}

/// `visualization_msgs/msg/Marker` (Humble and later: with texture and mesh file).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Marker {
    pub header: Header,
    pub ns: String,
    pub id: i32,
    pub r#type: i32,
    pub action: i32,
    pub pose: RosPose,
    pub scale: Vector3,
    pub color: ColorRgba,
    pub lifetime: RosDuration,
    pub frame_locked: bool,
    pub points: Vec<Vector3>,
    pub colors: Vec<ColorRgba>,
    pub texture_resource: String,
    pub texture: CompressedImage,
    pub uv_coordinates: Vec<UvCoordinate>,
    pub text: String,
    pub mesh_resource: String,
    pub mesh_file: MeshFile,
    pub mesh_use_embedded_materials: bool,
}

impl Marker {
    pub const LINE_STRIP: i32 = 4;
    pub const LINE_LIST: i32 = 5;
    pub const CUBE_LIST: i32 = 6;
    pub const SPHERE_LIST: i32 = 7;
    pub const ADD: i32 = 0;
    pub const DELETE: i32 = 2;
    pub const DELETEALL: i32 = 3;

    /// A marker of `kind` in namespace `ns`, posed at the identity in `header`'s frame.
    pub fn new(header: Header, ns: &str, id: i32, kind: i32) -> Self {
        Self {
            header,
            ns: ns.into(),
            id,
            r#type: kind,
            action: Self::ADD,
            pose: RosPose::IDENTITY,
            ..Default::default()
        }
    }
}

/// `visualization_msgs/msg/MarkerArray`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MarkerArray {
    pub markers: Vec<Marker>,
}

/// `visualization_msgs/msg/ImageMarker`: an annotation drawn on an image
/// (points in pixels), which Foxglove's Image panel and RViz overlay.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ImageMarker {
    pub header: Header,
    pub ns: String,
    pub id: i32,
    pub r#type: i32,
    pub action: i32,
    pub position: Vector3,
    pub scale: f32,
    pub outline_color: ColorRgba,
    pub filled: u8,
    pub fill_color: ColorRgba,
    pub lifetime: RosDuration,
    pub points: Vec<Vector3>,
    pub outline_colors: Vec<ColorRgba>,
}

impl ImageMarker {
    pub const POINTS: i32 = 4;
}

/// `sensor_msgs/msg/PointField`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

impl PointField {
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
}

/// `sensor_msgs/msg/PointCloud2`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2 {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: Vec<u8>,
    pub is_dense: bool,
}

impl PointCloud2 {
    /// An unordered cloud of coloured points: `x y z` float32 and `rgb`
    /// packed as PCL does (0x00RRGGBB in a uint32), 16 bytes a point.
    pub fn xyz_rgb(header: Header, points: &[([f32; 3], [u8; 3])]) -> Self {
        let field = |name: &str, offset, datatype| PointField {
            name: name.into(),
            offset,
            datatype,
            count: 1,
        };
        let mut data = Vec::with_capacity(points.len() * 16);
        for (p, c) in points {
            for v in p {
                data.extend_from_slice(&v.to_le_bytes());
            }
            let rgb = (c[0] as u32) << 16 | (c[1] as u32) << 8 | c[2] as u32;
            data.extend_from_slice(&rgb.to_le_bytes());
        }
        Self {
            header,
            height: 1,
            width: points.len() as u32,
            fields: vec![
                field("x", 0, PointField::FLOAT32),
                field("y", 4, PointField::FLOAT32),
                field("z", 8, PointField::FLOAT32),
                field("rgb", 12, PointField::UINT32),
            ],
            is_bigendian: false,
            point_step: 16,
            row_step: points.len() as u32 * 16,
            data,
            is_dense: true,
        }
    }
}

const COLOR_MSG: &str = "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n";
const DURATION_MSG: &str = "int32 sec\nuint32 nanosec\n";

impl RosMessage for MarkerArray {
    const NAME: &'static str = "visualization_msgs/msg/MarkerArray";
    fn definition() -> String {
        let mut deps = vec![(
            "visualization_msgs/Marker",
            "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring texture_resource\nsensor_msgs/CompressedImage texture\nUVCoordinate[] uv_coordinates\nstring text\nstring mesh_resource\nMeshFile mesh_file\nbool mesh_use_embedded_materials\n",
        )];
        deps.extend(HEADER_DEPS);
        deps.extend([
            ("geometry_msgs/Pose", POSE_MSG),
            ("geometry_msgs/Point", POINT_MSG),
            ("geometry_msgs/Quaternion", QUATERNION_MSG),
            ("geometry_msgs/Vector3", POINT_MSG),
            ("std_msgs/ColorRGBA", COLOR_MSG),
            ("builtin_interfaces/Duration", DURATION_MSG),
            (
                "sensor_msgs/CompressedImage",
                "std_msgs/Header header\nstring format\nuint8[] data\n",
            ),
            ("visualization_msgs/UVCoordinate", "float32 u\nfloat32 v\n"),
            (
                "visualization_msgs/MeshFile",
                "string filename\nuint8[] data\n",
            ),
        ]);
        with_deps("visualization_msgs/Marker[] markers\n", &deps)
    }
}

impl RosMessage for ImageMarker {
    const NAME: &'static str = "visualization_msgs/msg/ImageMarker";
    fn definition() -> String {
        let mut deps = HEADER_DEPS.to_vec();
        deps.extend([
            ("geometry_msgs/Point", POINT_MSG),
            ("std_msgs/ColorRGBA", COLOR_MSG),
            ("builtin_interfaces/Duration", DURATION_MSG),
        ]);
        with_deps(
            "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Point position\nfloat32 scale\nstd_msgs/ColorRGBA outline_color\nuint8 filled\nstd_msgs/ColorRGBA fill_color\nbuiltin_interfaces/Duration lifetime\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] outline_colors\n",
            &deps,
        )
    }
}

impl RosMessage for PointCloud2 {
    const NAME: &'static str = "sensor_msgs/msg/PointCloud2";
    fn definition() -> String {
        let mut deps = HEADER_DEPS.to_vec();
        deps.push((
            "sensor_msgs/PointField",
            "string name\nuint32 offset\nuint8 datatype\nuint32 count\n",
        ));
        with_deps(
            "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
            &deps,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::super::{from_cdr, to_cdr, Time};
    use super::*;

    #[test]
    fn markers_and_clouds_round_trip() {
        let header = Header {
            stamp: Time { sec: 3, nanosec: 4 },
            frame_id: "base_link".into(),
        };
        let mut m = Marker::new(header.clone(), "candidates", 7, Marker::LINE_LIST);
        m.points = vec![
            Vector3 {
                x: 1.0,
                y: 2.0,
                z: 3.0
            };
            2
        ];
        m.color = ColorRgba::new(0.1, 0.2, 0.3, 1.0);
        let a = MarkerArray { markers: vec![m] };
        assert_eq!(from_cdr::<MarkerArray>(&to_cdr(&a)).unwrap(), a);
        let c = PointCloud2::xyz_rgb(header, &[([1.0, 2.0, 3.0], [255, 128, 1])]);
        assert_eq!(c.data.len(), 16);
        assert_eq!(&c.data[12..16], &0x00ff_8001u32.to_le_bytes());
        assert_eq!(from_cdr::<PointCloud2>(&to_cdr(&c)).unwrap(), c);
    }

    #[test]
    fn marker_definition_names_every_type_it_uses() {
        let d = MarkerArray::definition();
        for ty in [
            "visualization_msgs/Marker",
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "builtin_interfaces/Duration",
            "geometry_msgs/Pose",
            "geometry_msgs/Point",
            "geometry_msgs/Vector3",
            "geometry_msgs/Quaternion",
            "std_msgs/ColorRGBA",
            "sensor_msgs/CompressedImage",
            "visualization_msgs/UVCoordinate",
            "visualization_msgs/MeshFile",
        ] {
            assert_eq!(d.matches(&format!("MSG: {ty}\n")).count(), 1, "{ty}");
        }
    }
}
