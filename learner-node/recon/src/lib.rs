//! Reconstruction of a k-capture segment into a 3D scene representation,
//! and rendering it back at other poses: PrefView's reconstruction library,
//! usable alone: fit [`View`]s ([`Reconstructor::fit`]), render poses,
//! save and load a model (`examples/fit_and_render.rs` does all four on a
//! scene it ray-traces itself).
//!
//! It owns the backends, the image metrics a render is scored by
//! ([`metrics`]) and PNG reading and writing ([`imageio`]); poses, rays and
//! intrinsics are the `geometry` crate's. It may import `geometry` and
//! `protocol`'s message types, and nothing of the learner: no
//! configuration, store, session or page. It is the hot loops' crate: the
//! workspace builds it at opt-level 3 even in debug builds.
//!
//! Backends implement [`Reconstructor`]: [`grid`] is the built-in CPU voxel
//! radiance field; [`gaussians`] is the built-in CPU 3D Gaussian splatting;
//! [`external`] runs a GPU trainer (nerfstudio, instant-ngp)
//! on an exported dataset. A fit runs as a background [`ReconJob`] with
//! progress and cancellation.

// Kernels index channels and corners by number, as the maths does.
#![allow(clippy::needless_range_loop)]

pub mod external;
pub mod gaussians;
pub mod grid;
pub mod imageio;
pub mod metrics;
#[cfg(test)]
pub(crate) mod test_scenes;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use nalgebra::{Isometry3, Point3, Vector3};
use protocol::{CameraIntrinsics, Capture, Encoding};

/// What can go wrong in a reconstruction.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReconError {
    /// A reconstruction needs at least two views.
    #[error("a reconstruction needs at least 2 captures, got {got}")]
    TooFewCaptures { got: usize },
    /// All views must share one resolution and encoding.
    #[error("capture {index} is {got}, the first one is {want}; all captures of a segment must share size and encoding")]
    Mismatched {
        index: usize,
        got: String,
        want: String,
    },
    /// A pose that cannot be a camera.
    #[error("capture {index} has a degenerate pose: {reason}")]
    DegeneratePose { index: usize, reason: String },
    /// The job was cancelled.
    #[error("reconstruction cancelled")]
    Cancelled,
    /// The external trainer failed or timed out.
    #[error("external reconstruction failed: {reason}\n--- stderr ---\n{stderr}")]
    External { reason: String, stderr: String },
    /// A model file could not be read or written.
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
}

/// One view of a segment: an rgb8 image with its pose and intrinsics.
#[derive(Debug, Clone)]
pub struct View {
    /// Tightly packed rgb8, `intrinsics.width × intrinsics.height`.
    pub rgb: Vec<u8>,
    /// Optional ROI mask (mono8, 255 inside).
    pub mask: Option<Vec<u8>>,
    /// Camera optical frame in base_link.
    pub world_from_camera: Isometry3<f64>,
    /// Pinhole intrinsics (pixel centres at +0.5).
    pub intrinsics: CameraIntrinsics,
}

impl View {
    /// World direction of the ray through pixel centre (u + 0.5, v + 0.5)... or any subpixel.
    pub fn ray(&self, u: f64, v: f64) -> (Point3<f64>, Vector3<f64>) {
        self.intrinsics.ray(&self.world_from_camera, u, v)
    }
}

impl View {
    /// The view at 1/`factor` of its resolution (the quick fidelity):
    /// box-filtered colour, the mask's block mean thresholded at half, the
    /// intrinsics scaled (pixel corners stay at integer coordinates).
    pub fn downsampled(&self, factor: u32) -> View {
        let k = &self.intrinsics;
        let (w, h, f) = (k.width as usize, k.height as usize, factor.max(1) as usize);
        View {
            rgb: crate::imageio::downsample(&self.rgb, w, h, 3, f),
            mask: self.mask.as_ref().map(|m| {
                crate::imageio::downsample(m, w, h, 1, f)
                    .into_iter()
                    .map(|v| if v >= 128 { 255 } else { 0 })
                    .collect()
            }),
            world_from_camera: self.world_from_camera,
            intrinsics: k.scaled(factor),
        }
    }
}

/// The point nearest every view's optical axis, least squares (what the views look at).
pub fn look_at_point(views: &[View]) -> Point3<f64> {
    geometry::axes_meeting_point(views.iter().map(|v| v.world_from_camera)).unwrap_or_else(|| {
        let (o, d) = views[0].ray(views[0].intrinsics.cx, views[0].intrinsics.cy);
        o + d * 0.25
    })
}

/// The point the candidate cameras of a description look at (the origin
/// when their optical axes are all parallel).
pub fn look_at_target(d: &protocol::Description) -> Point3<f64> {
    geometry::axes_meeting_point(
        d.candidates
            .iter()
            .filter_map(|v| v.world_from_camera.to_isometry().ok()),
    )
    .unwrap_or_else(Point3::origin)
}

/// Seconds since the Unix epoch (0 on a clock set before it): the time
/// stamps of work folders here and of the preference store's rows.
pub fn unix_seconds() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// The logistic function (colour and opacity activations of the backends).
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Turns captures into views, checking what a reconstruction needs.
pub fn views_from_captures(
    captures: &[Capture],
    k: &CameraIntrinsics,
) -> Result<Vec<View>, ReconError> {
    if captures.len() < 2 {
        return Err(ReconError::TooFewCaptures {
            got: captures.len(),
        });
    }
    let first = &captures[0].image;
    let want = format!(
        "{}×{} {}",
        first.width,
        first.height,
        first.encoding.ros_name()
    );
    let mut views = Vec::with_capacity(captures.len());
    for (index, c) in captures.iter().enumerate() {
        let img = &c.image;
        let got = format!("{}×{} {}", img.width, img.height, img.encoding.ros_name());
        if got != want
            || img.encoding != Encoding::Rgb8
            || img.width != k.width
            || img.height != k.height
        {
            return Err(ReconError::Mismatched {
                index,
                got,
                want: format!("{}×{} rgb8", k.width, k.height),
            });
        }
        let pose =
            c.meta
                .world_from_camera
                .to_isometry()
                .map_err(|e| ReconError::DegeneratePose {
                    index,
                    reason: e.to_string(),
                })?;
        let packed = (img.width * 3) as usize;
        let rgb = if img.step as usize == packed {
            img.data.to_vec()
        } else {
            img.data
                .chunks(img.step as usize)
                .flat_map(|r| r[..packed].to_vec())
                .collect()
        };
        let mask = c
            .roi_mask
            .as_ref()
            .filter(|m| m.width == img.width && m.height == img.height)
            .map(|m| m.data.to_vec());
        views.push(View {
            rgb,
            mask,
            world_from_camera: pose,
            intrinsics: *k,
        });
    }
    // Two cameras at the same place see nothing in depth.
    let spread = views
        .iter()
        .map(|v| {
            (v.world_from_camera.translation.vector - views[0].world_from_camera.translation.vector)
                .norm()
        })
        .fold(0.0, f64::max);
    if spread < 1e-3 {
        return Err(ReconError::DegeneratePose {
            index: 1,
            reason: format!("all cameras lie within {spread:.4} m of each other"),
        });
    }
    Ok(views)
}

/// A render: rgb8 plus expected depth (Σ weight·t, metres along the ray, not
/// normalised: divide by the opacity for the surface's) and opacity.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub opacity: Vec<f32>,
}

/// A fitted scene representation.
pub trait SceneModel: Send + Sync {
    /// Backend name (`grid`, `external:<name>`).
    fn backend(&self) -> &str;
    /// Renders the view at `world_from_camera` with intrinsics `k`.
    fn render(&self, world_from_camera: &Isometry3<f64>, k: &CameraIntrinsics) -> Rendered;
    /// Renders several views; a backend that pays per call (the external
    /// trainer's render command loads its model each time) does them at once.
    fn render_all(&self, poses: &[Isometry3<f64>], k: &CameraIntrinsics) -> Vec<Rendered> {
        poses.iter().map(|p| self.render(p, k)).collect()
    }
    /// Saves to `path`; [`Reconstructor::load`] of the same backend reads it back.
    fn save(&self, path: &Path) -> Result<(), ReconError>;
    /// The model's surface as coloured points in `base_link` metres (the
    /// grid's occupied voxels, the Gaussians' centres) for the live view and
    /// the recording; none from a backend that cannot say (external).
    fn points(&self) -> Vec<([f32; 3], [u8; 3])> {
        vec![]
    }
}

/// Progress (0..=1000) and cancellation shared with a running fit.
#[derive(Debug, Default)]
pub struct JobControl {
    progress: AtomicU32,
    cancel: AtomicBool,
}

impl JobControl {
    /// Fraction done, 0 to 1.
    pub fn progress(&self) -> f32 {
        self.progress.load(Ordering::Relaxed) as f32 / 1000.0
    }
    /// Reports progress (the fit calls this).
    pub fn set_progress(&self, fraction: f32) {
        self.progress.store(
            (fraction.clamp(0.0, 1.0) * 1000.0) as u32,
            Ordering::Relaxed,
        );
    }
    /// Asks the fit to stop.
    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }
    /// Whether cancellation was asked for.
    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
}

/// A way to turn views into a [`SceneModel`].
pub trait Reconstructor: Send + Sync {
    /// Backend name.
    fn name(&self) -> &str;
    /// Fits the views; checks `control` for cancellation and reports progress on it.
    fn fit(&self, views: &[View], control: &JobControl) -> Result<Box<dyn SceneModel>, ReconError>;
    /// Loads a model this backend saved.
    fn load(&self, path: &Path) -> Result<Box<dyn SceneModel>, ReconError>;
    /// File extension of the models it saves.
    fn model_extension(&self) -> &str {
        "safetensors"
    }
}

/// A reconstruction running in the background; its model is saved to `path` when done.
pub struct ReconJob {
    control: Arc<JobControl>,
    handle: Option<JoinHandle<Result<Arc<dyn SceneModel>, ReconError>>>,
    /// Where the model is saved.
    pub path: PathBuf,
}

impl ReconJob {
    /// Starts fitting `views` with `backend` on a thread of its own.
    pub fn spawn(backend: Arc<dyn Reconstructor>, views: Vec<View>, path: PathBuf) -> Self {
        let control = Arc::new(JobControl::default());
        let c = control.clone();
        let p = path.clone();
        let handle = std::thread::Builder::new()
            .name("recon".into())
            .spawn(move || {
                let model: Arc<dyn SceneModel> = Arc::from(backend.fit(&views, &c)?);
                model.save(&p)?;
                c.set_progress(1.0);
                Ok(model)
            })
            .expect("spawn reconstruction thread");
        Self {
            control,
            handle: Some(handle),
            path,
        }
    }

    /// Fraction done.
    pub fn progress(&self) -> f32 {
        self.control.progress()
    }
    /// Asks the job to stop; `wait` then returns [`ReconError::Cancelled`].
    pub fn cancel(&self) {
        self.control.cancel();
    }
    /// True once the job has finished (successfully or not).
    pub fn is_finished(&self) -> bool {
        self.handle.as_ref().is_none_or(|h| h.is_finished())
    }
    /// Waits for the result.
    pub fn wait(mut self) -> Result<Arc<dyn SceneModel>, ReconError> {
        self.handle
            .take()
            .expect("waited once")
            .join()
            .unwrap_or_else(|_| {
                Err(ReconError::External {
                    reason: "the reconstruction thread panicked".into(),
                    stderr: String::new(),
                })
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{CaptureMeta, CapturePurpose, Image, ImageLayout, Pose};

    fn capture(w: u32, h: u32, x: f64, rot: [f64; 4]) -> Capture {
        Capture {
            meta: CaptureMeta {
                sequence: 0,
                viewpoint_id: 0,
                purpose: CapturePurpose::Train,
                stamp_ns: 0,
                world_from_camera: Pose {
                    translation: [x, 0.0, 0.3],
                    rotation_xyzw: rot,
                },
                joint_positions: vec![],
                path_length_m: 0.0,
                move_duration_s: 0.0,
            },
            image: Image::new(
                ImageLayout::packed(w, h, Encoding::Rgb8),
                vec![0u8; (w * h * 3) as usize],
            )
            .unwrap(),
            roi_mask: None,
        }
    }

    const K: CameraIntrinsics = CameraIntrinsics {
        width: 8,
        height: 6,
        fx: 8.0,
        fy: 8.0,
        cx: 4.0,
        cy: 3.0,
    };
    const DOWN: [f64; 4] = [1.0, 0.0, 0.0, 0.0];

    #[test]
    fn bad_segments_are_refused_with_the_reason() {
        assert!(matches!(
            views_from_captures(&[capture(8, 6, 0.0, DOWN)], &K),
            Err(ReconError::TooFewCaptures { got: 1 })
        ));
        let e = views_from_captures(&[capture(8, 6, 0.0, DOWN), capture(16, 6, 0.1, DOWN)], &K)
            .unwrap_err();
        assert!(matches!(e, ReconError::Mismatched { index: 1, .. }), "{e}");
        assert!(e.to_string().contains("16×6"), "{e}");
        let e = views_from_captures(
            &[
                capture(8, 6, 0.0, DOWN),
                capture(8, 6, 0.1, [0.0, 0.0, 0.0, 0.0]),
            ],
            &K,
        )
        .unwrap_err();
        assert!(
            matches!(e, ReconError::DegeneratePose { index: 1, .. }),
            "{e}"
        );
        let e = views_from_captures(&[capture(8, 6, 0.0, DOWN), capture(8, 6, 0.0, DOWN)], &K)
            .unwrap_err();
        assert!(e.to_string().contains("within"), "{e}");
        assert_eq!(
            views_from_captures(&[capture(8, 6, 0.0, DOWN), capture(8, 6, 0.1, DOWN)], &K)
                .unwrap()
                .len(),
            2
        );
    }
}
