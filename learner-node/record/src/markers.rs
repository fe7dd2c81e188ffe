//! The session's 3D scene as ROS visualization messages, for the live view
//! and the recording alike (Foxglove's 3D panel and RViz read both):
//!
//! - [`VIEWPOINTS_TOPIC`] (`visualization_msgs/msg/MarkerArray`): every
//!   candidate viewpoint as a camera frustum (grey), the held-out evaluation
//!   viewpoints (blue), the current segment's visited ones (orange) and its
//!   path through them as a line strip;
//! - [`ROI_TOPIC`] (`MarkerArray`): the regions of interest lifted to 3D (the
//!   ROI set's voxels as a cube list), when the inspector marks them;
//! - `ROI_OUTLINE_TOPIC` (`visualization_msgs/msg/ImageMarker`): each
//!   capture's ROI mask outlined on its colour image;
//! - [`CLOUD_TOPIC`] (`sensor_msgs/msg/PointCloud2`): a segment's
//!   reconstruction when its fit finishes: occupied voxels (grid) or
//!   Gaussian centres, coloured.
//!
//! Everything is in `base_link`, in metres.

use nalgebra::{Isometry3, Point3};
use protocol::ros::{
    ColorRgba, Header, ImageMarker, Marker, MarkerArray, PointCloud2, Time, Vector3, WORLD_FRAME,
};
use protocol::{CameraIntrinsics, Description, Viewpoint};

pub const VIEWPOINTS_TOPIC: &str = "/prefview/viewpoints";
pub const ROI_TOPIC: &str = "/prefview/roi/cells";
pub const CLOUD_TOPIC: &str = "/prefview/reconstruction/points";

/// Depth of a drawn frustum, metres (a few centimetres: the candidates stand
/// 0.2 to 0.4 m from the tiles).
pub const FRUSTUM_DEPTH_M: f64 = 0.04;
/// Line width of frustums and the path, metres.
const LINE_M: f64 = 0.002;

const CANDIDATE: ColorRgba = ColorRgba::new(0.6, 0.6, 0.6, 0.6);
const EVALUATION: ColorRgba = ColorRgba::new(0.2, 0.5, 1.0, 0.9);
const VISITED: ColorRgba = ColorRgba::new(1.0, 0.55, 0.0, 1.0);
const ROI: ColorRgba = ColorRgba::new(1.0, 0.1, 0.3, 0.8);

fn header(stamp: Time) -> Header {
    Header {
        stamp,
        frame_id: WORLD_FRAME.into(),
    }
}

fn point(p: &Point3<f64>) -> Vector3 {
    Vector3 {
        x: p.x,
        y: p.y,
        z: p.z,
    }
}

/// A camera's frustum as a line list (4 edges from the optical centre, the
/// 4 sides of the image rectangle at `depth`), in the world frame.
pub fn frustum(
    world_from_camera: &Isometry3<f64>,
    k: &CameraIntrinsics,
    depth: f64,
) -> Vec<Vector3> {
    let (w, h) = (k.width as f64, k.height as f64);
    let corners: Vec<Point3<f64>> = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
        .iter()
        .map(|(u, v)| world_from_camera * Point3::from(k.direction(*u, *v) * depth))
        .collect();
    let apex = world_from_camera * Point3::origin();
    let mut lines = Vec::with_capacity(16);
    for i in 0..4 {
        lines.extend([point(&apex), point(&corners[i])]);
        lines.extend([point(&corners[i]), point(&corners[(i + 1) % 4])]);
    }
    lines
}

/// Frustums of every viewpoint, the visited ones of the current segment
/// highlighted, and the segment's path through them (in visiting order).
/// Markers keep their ids from message to message, so each replaces the last.
pub fn viewpoints(d: &Description, visited: &[u32], stamp: Time) -> MarkerArray {
    let pose = |v: &Viewpoint| v.world_from_camera.to_isometry().ok();
    let mut markers = vec![];
    let mut frustums = |ns: &str, vps: &[Viewpoint], colour: fn(u32) -> ColorRgba| {
        for v in vps {
            let Some(p) = pose(v) else { continue };
            let mut m = Marker::new(header(stamp), ns, v.id as i32, Marker::LINE_LIST);
            m.scale.x = LINE_M;
            m.color = colour(v.id);
            m.points = frustum(&p, &d.intrinsics, FRUSTUM_DEPTH_M);
            markers.push(m);
        }
    };
    frustums("evaluation", &d.evaluation, |_| EVALUATION);
    frustums("candidates", &d.candidates, |_| CANDIDATE);
    for m in markers.iter_mut().filter(|m| m.ns == "candidates") {
        if visited.contains(&(m.id as u32)) {
            m.color = VISITED;
            m.scale.x = 2.0 * LINE_M;
        }
    }
    let path: Vec<Vector3> = visited
        .iter()
        .filter_map(|id| d.candidates.iter().find(|c| c.id == *id))
        .filter_map(pose)
        .map(|p| point(&(p * Point3::origin())))
        .collect();
    let mut line = Marker::new(header(stamp), "path", 0, Marker::LINE_STRIP);
    line.scale.x = LINE_M;
    line.color = VISITED;
    if path.len() < 2 {
        // A strip needs two points: clear the last segment's.
        line.action = Marker::DELETE;
    } else {
        line.points = path;
    }
    markers.push(line);
    MarkerArray { markers }
}

/// The ROI set's voxels (cubes of `cell_m` at integer `cells`) as one cube list.
pub fn roi_cells(cell_m: f64, cells: &[[i32; 3]], stamp: Time) -> MarkerArray {
    let mut m = Marker::new(header(stamp), "roi", 0, Marker::CUBE_LIST);
    let c = cell_m;
    m.scale = Vector3 { x: c, y: c, z: c };
    m.color = ROI;
    m.points = cells
        .iter()
        .map(|[i, j, k]| Vector3 {
            x: (*i as f64 + 0.5) * c,
            y: (*j as f64 + 0.5) * c,
            z: (*k as f64 + 0.5) * c,
        })
        .collect();
    MarkerArray { markers: vec![m] }
}

/// The outline of a mono8 mask (255 inside) as image points: the inside
/// pixels with a 4-neighbour outside or on the image's edge, at pixel centres.
pub fn roi_outline(mask: &protocol::Image, header: Header) -> ImageMarker {
    let (w, h, step) = (
        mask.width as usize,
        mask.height as usize,
        mask.step as usize,
    );
    let inside = |x: usize, y: usize| mask.data[y * step + x] > 127;
    let mut points = vec![];
    for y in 0..h {
        for x in 0..w {
            if inside(x, y)
                && (x == 0
                    || y == 0
                    || x + 1 == w
                    || y + 1 == h
                    || !inside(x - 1, y)
                    || !inside(x + 1, y)
                    || !inside(x, y - 1)
                    || !inside(x, y + 1))
            {
                points.push(Vector3 {
                    x: x as f64 + 0.5,
                    y: y as f64 + 0.5,
                    z: 0.0,
                });
            }
        }
    }
    ImageMarker {
        header,
        ns: "roi".into(),
        r#type: ImageMarker::POINTS,
        scale: (w as f32 / 320.0).max(1.0),
        outline_color: ROI,
        points,
        ..Default::default()
    }
}

/// A reconstruction's coloured points as a cloud.
pub fn cloud(points: &[([f32; 3], [u8; 3])], stamp: Time) -> PointCloud2 {
    PointCloud2::xyz_rgb(header(stamp), points)
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::ros::{from_cdr, to_cdr};

    fn k() -> CameraIntrinsics {
        CameraIntrinsics {
            width: 4,
            height: 2,
            fx: 2.0,
            fy: 2.0,
            cx: 2.0,
            cy: 1.0,
        }
    }

    #[test]
    fn a_frustum_opens_along_the_optical_axis() {
        let at = Isometry3::translation(1.0, 0.0, 0.0);
        let l = frustum(&at, &k(), 0.1);
        assert_eq!(l.len(), 16);
        // The apex is the camera's centre; the first corner (0, 0) lies at
        // (-cx/fx, -cy/fy, 1)·depth from it, in front (+z, REP 103).
        assert_eq!((l[0].x, l[0].y, l[0].z), (1.0, 0.0, 0.0));
        assert!((l[1].x - 0.9).abs() < 1e-12 && (l[1].y + 0.05).abs() < 1e-12);
        assert!((l[1].z - 0.1).abs() < 1e-12);
    }

    #[test]
    fn visited_viewpoints_are_highlighted_and_joined() {
        let vp = |id, x| Viewpoint {
            id,
            world_from_camera: protocol::Pose::from_isometry(&Isometry3::translation(x, 0.0, 0.5)),
            roi_kind: None,
        };
        let d = Description {
            arm: "ur3e".into(),
            backend: "sim".into(),
            scene: "s".into(),
            joints: vec![],
            intrinsics: k(),
            candidates: vec![vp(1, 0.0), vp(2, 0.1), vp(3, 0.2)],
            evaluation: vec![vp(9, 0.3)],
            path_cost_m: vec![0.0; 9],
            candidates_rejected: 0,
        };
        let a = viewpoints(&d, &[3, 1], Time::default());
        let by = |ns: &str, id: i32| a.markers.iter().find(|m| m.ns == ns && m.id == id).unwrap();
        assert_eq!(by("candidates", 3).color, VISITED);
        assert_eq!(by("candidates", 2).color, CANDIDATE);
        assert_eq!(by("evaluation", 9).color, EVALUATION);
        let path = by("path", 0);
        assert_eq!(path.action, Marker::ADD);
        assert_eq!(path.points.len(), 2);
        assert!((path.points[0].x - 0.2).abs() < 1e-12, "visiting order");
        assert_eq!(
            viewpoints(&d, &[2], Time::default())
                .markers
                .last()
                .unwrap()
                .action,
            Marker::DELETE
        );
        let back: MarkerArray = from_cdr(&to_cdr(&a)).unwrap();
        assert_eq!(back, a);
    }

    #[test]
    fn an_outline_keeps_the_edge_of_the_mask_only() {
        // A 3×3 square inside a 5×5 image: its 8 border pixels, not its centre.
        let mut data = vec![0u8; 25];
        for y in 1..4 {
            for x in 1..4 {
                data[y * 5 + x] = 255;
            }
        }
        let layout = protocol::ImageLayout::packed(5, 5, protocol::Encoding::Mono8);
        let m = roi_outline(
            &protocol::Image::new(layout, data).unwrap(),
            Header::default(),
        );
        assert_eq!(m.points.len(), 8);
        assert!(!m.points.iter().any(|p| p.x == 2.5 && p.y == 2.5));
        assert!(m.points.iter().any(|p| p.x == 1.5 && p.y == 1.5));
        let back: ImageMarker = from_cdr(&to_cdr(&m)).unwrap();
        assert_eq!(back, m);
    }

    #[test]
    fn roi_cubes_sit_at_voxel_centres() {
        let m = &roi_cells(0.01, &[[0, 1, -1]], Time::default()).markers[0];
        let p = m.points[0];
        assert!(
            (p.x - 0.005).abs() < 1e-12
                && (p.y - 0.015).abs() < 1e-12
                && (p.z + 0.005).abs() < 1e-12
        );
        assert_eq!(m.scale.x, 0.01);
    }
}
