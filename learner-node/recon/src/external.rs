//! The path to the GPU tools (Instant-NGP, nerfstudio's splatfacto, PGSR):
//! a segment is exported as a nerfstudio / Instant-NGP dataset and as COLMAP
//! text, a configured command trains on it, and another renders the requested
//! poses, whose images are read back.
//!
//! Conventions: `transform_matrix` is camera-to-world in OpenGL axes (x right,
//! y up, z backwards), converted from the optical frame (x right, y down,
//! z forward) at this edge only; COLMAP's `images.txt` holds world-to-camera
//! in the optical frame with quaternions w, x, y, z.
//!
//! Command templates are argument lists with placeholders: `{data}` (dataset
//! directory with `transforms.json`), `{work}` (the trainer's output),
//! `{poses}` (`render_poses.json`, transforms.json-style), `{camera_path}`
//! (the same poses as a nerfstudio camera path), `{renders}` (where the
//! renders must appear, one PNG per pose, in order), `{width}`, `{height}`.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Matrix4, Rotation3, Translation3, UnitQuaternion};
use protocol::CameraIntrinsics;
use serde::{Deserialize, Serialize};

use super::{JobControl, ReconError, Reconstructor, Rendered, SceneModel, View};

/// The external backend's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ExternalConfig {
    /// Name in reports, e.g. `splatfacto`.
    pub name: String,
    /// Training command: program and arguments, with placeholders (`{data}`,
    /// `{work}`), run without a shell; a placeholder inside a `sh -c` script
    /// is refused (pass it after the script and read it as `"$1"`).
    pub train: Vec<String>,
    /// Render command: program and arguments, with placeholders (`{data}`, `{work}`,
    /// `{poses}`, `{camera_path}`, `{renders}`, `{width}`, `{height}`), as
    /// `train`.
    pub render: Vec<String>,
    /// Where datasets and outputs go.
    pub work_dir: PathBuf,
    /// Longest a command may run, seconds.
    pub timeout_s: f64,
}

/// The placeholders a command template may hold.
pub const PLACEHOLDERS: [&str; 7] = [
    "{data}",
    "{work}",
    "{poses}",
    "{camera_path}",
    "{renders}",
    "{width}",
    "{height}",
];

/// Programs that run the argument after `-c` as a shell script.
const SHELLS: [&str; 7] = ["sh", "bash", "dash", "zsh", "ksh", "ash", "mksh"];

impl ExternalConfig {
    /// Refuses templates that would put a path into a shell script: a
    /// placeholder is substituted as (part of) one argument, which is safe for
    /// a program's own arguments but not inside the script of `sh -c` (or
    /// bash, dash, … also behind `env` or `busybox`), where a folder named
    /// `x;id>/tmp/p;#` would run as commands. The script reads the paths as
    /// `"$1"`, `"$2"`, … from the arguments after it instead.
    pub fn check(&self) -> Result<(), String> {
        for (what, t) in [("train", &self.train), ("render", &self.render)] {
            if t.is_empty() {
                return Err(format!(
                    "recon.external.{what} is empty: give the program and its arguments"
                ));
            }
            check_template(what, t)?;
        }
        Ok(())
    }
}

/// See [`ExternalConfig::check`].
fn check_template(what: &str, t: &[String]) -> Result<(), String> {
    let Some(script) = shell_script(t) else {
        return Ok(());
    };
    if let Some(p) = PLACEHOLDERS.iter().find(|p| t[script].contains(**p)) {
        return Err(format!(
            "recon.external.{what}: the shell script of {:?} (argument {script}) contains {p}: \
             a path put into a script runs as commands if it holds a quote or a `;`. Pass it as \
             an argument after the script and read it there as \"$1\", e.g. \
             [\"sh\", \"-c\", \"ns-render … --output-path \\\"$1\\\"\", \"sh\", \"{{renders}}\"]",
            t[..script].join(" ")
        ));
    }
    Ok(())
}

/// The index of the script argument when `t` runs a shell with `-c`.
fn shell_script(t: &[String]) -> Option<usize> {
    let name = |a: &str| a.rsplit('/').next().unwrap_or(a).to_string();
    let mut i = 0;
    // `env [-i] [NAME=value …] sh …` and `busybox sh …`.
    if name(t.first()?) == "env" {
        i = 1;
        while t
            .get(i)
            .is_some_and(|a| a.starts_with('-') || a.contains('='))
        {
            i += 1;
        }
    }
    if name(t.get(i)?) == "busybox" {
        i += 1;
    }
    if !SHELLS.contains(&name(t.get(i)?).as_str()) {
        return None;
    }
    // Options up to the script: `-c`, `-ec`, `-o pipefail`, `--norc`, `--`.
    let mut has_c = false;
    let mut j = i + 1;
    while let Some(a) = t.get(j) {
        if a == "--" {
            j += 1;
            break;
        }
        if !(a.starts_with('-') || a.starts_with('+')) || a.len() < 2 {
            break;
        }
        if !a.starts_with("--") && a[1..].contains('c') {
            has_c = true;
        }
        j += if a == "-o" || a == "+o" { 2 } else { 1 };
    }
    (has_c && j < t.len()).then_some(j)
}

/// OpenGL camera axes from optical ones: flip y and z.
fn gl_from_cv() -> Matrix4<f64> {
    Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0))
}

/// `transform_matrix` (camera-to-world, OpenGL axes) of an optical-frame pose.
pub fn transform_matrix(world_from_camera: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let m = world_from_camera.to_homogeneous() * gl_from_cv();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// The optical-frame pose of a `transform_matrix`.
pub fn pose_from_transform_matrix(t: &[[f64; 4]; 4]) -> Result<Isometry3<f64>, String> {
    let m = Matrix4::from_fn(|r, c| t[r][c]) * gl_from_cv();
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    if (r.transpose() * r - nalgebra::Matrix3::identity()).norm() > 1e-6 {
        return Err("transform_matrix rotation is not orthonormal".into());
    }
    Ok(Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    ))
}

/// One frame of `transforms.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    pub file_path: String,
    pub transform_matrix: [[f64; 4]; 4],
    /// The capture's region-of-interest mask (255 inside). Not `mask_path`:
    /// nerfstudio reads that as the pixels to train on (0 = never sampled),
    /// which would train on the ROI alone and leave the rest of the scene
    /// unfitted; no trainer reads this key.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub roi_mask_path: Option<String>,
}

/// `transforms.json` as nerfstudio and Instant-NGP read it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Transforms {
    pub camera_model: String,
    pub fl_x: f64,
    pub fl_y: f64,
    pub cx: f64,
    pub cy: f64,
    pub w: u32,
    pub h: u32,
    pub frames: Vec<Frame>,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> ReconError + '_ {
    move |e| ReconError::File {
        path: path.into(),
        reason: e.to_string(),
    }
}

fn transforms_for(k: &CameraIntrinsics, frames: Vec<Frame>) -> Transforms {
    Transforms {
        camera_model: "OPENCV".into(),
        fl_x: k.fx,
        fl_y: k.fy,
        cx: k.cx,
        cy: k.cy,
        w: k.width,
        h: k.height,
        frames,
    }
}

/// Writes `dir/transforms.json`, `dir/images/`, `dir/masks/` and COLMAP text in `dir/colmap/`.
pub fn export_dataset(views: &[View], dir: &Path) -> Result<Transforms, ReconError> {
    for sub in ["images", "masks", "colmap"] {
        std::fs::create_dir_all(dir.join(sub)).map_err(io(dir))?;
    }
    let k = views
        .first()
        .ok_or(ReconError::TooFewCaptures { got: 0 })?
        .intrinsics;
    let mut frames = Vec::new();
    let mut images_txt = String::from("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME (world-to-camera, optical frame)\n# POINTS2D (none)\n");
    for (i, v) in views.iter().enumerate() {
        let name = format!("frame_{i:04}.png");
        let img = dir.join("images").join(&name);
        crate::imageio::write_raw_png(&img, k.width, k.height, 3, &v.rgb).map_err(|e| {
            ReconError::File {
                path: img.clone(),
                reason: format!("{e:#}"),
            }
        })?;
        let roi_mask_path = match &v.mask {
            Some(m) => {
                let p = dir.join("masks").join(&name);
                crate::imageio::write_raw_png(&p, k.width, k.height, 1, m).map_err(|e| {
                    ReconError::File {
                        path: p.clone(),
                        reason: format!("{e:#}"),
                    }
                })?;
                Some(format!("masks/{name}"))
            }
            None => None,
        };
        frames.push(Frame {
            file_path: format!("images/{name}"),
            transform_matrix: transform_matrix(&v.world_from_camera),
            roi_mask_path,
        });
        let cw = v.world_from_camera.inverse();
        let q = cw.rotation.quaternion();
        let t = cw.translation.vector;
        images_txt += &format!(
            "{} {} {} {} {} {} {} {} 1 {name}\n\n",
            i + 1,
            q.w,
            q.i,
            q.j,
            q.k,
            t.x,
            t.y,
            t.z
        );
    }
    let t = transforms_for(&k, frames);
    let write = |p: PathBuf, text: String| {
        std::fs::write(&p, text).map_err(|e| ReconError::File {
            path: p.clone(),
            reason: e.to_string(),
        })
    };
    write(
        dir.join("transforms.json"),
        serde_json::to_string_pretty(&t).unwrap(),
    )?;
    write(
        dir.join("colmap/cameras.txt"),
        format!(
            "# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n1 PINHOLE {} {} {} {} {} {}\n",
            k.width, k.height, k.fx, k.fy, k.cx, k.cy
        ),
    )?;
    write(dir.join("colmap/images.txt"), images_txt)?;
    write(
        dir.join("colmap/points3D.txt"),
        "# empty: poses are known\n".into(),
    )?;
    Ok(t)
}

/// Reads a `transforms.json` back into optical-frame poses.
pub fn import_poses(path: &Path) -> Result<Vec<Isometry3<f64>>, ReconError> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    let t: Transforms = serde_json::from_str(&text).map_err(|e| ReconError::File {
        path: path.into(),
        reason: e.to_string(),
    })?;
    t.frames
        .iter()
        .map(|f| {
            pose_from_transform_matrix(&f.transform_matrix).map_err(|reason| ReconError::File {
                path: path.into(),
                reason,
            })
        })
        .collect()
}

fn run(
    template: &[String],
    subst: &[(&str, String)],
    timeout: Duration,
    what: &str,
) -> Result<(), ReconError> {
    check_template(what, template).map_err(|reason| ReconError::External {
        reason,
        stderr: String::new(),
    })?;
    let args: Vec<String> = template
        .iter()
        .map(|a| {
            subst
                .iter()
                .fold(a.clone(), |acc, (k, v)| acc.replace(k, v))
        })
        .collect();
    let (prog, rest) = args.split_first().ok_or_else(|| ReconError::External {
        reason: format!("the {what} command is empty"),
        stderr: String::new(),
    })?;
    let mut child = Command::new(prog)
        .args(rest)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| ReconError::External {
            reason: format!("cannot start {what} command {prog:?}: {e}"),
            stderr: String::new(),
        })?;
    let stderr = child.stderr.take();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        if let Some(mut e) = stderr {
            use std::io::Read;
            let _ = e.read_to_string(&mut s);
        }
        s
    });
    let started = Instant::now();
    loop {
        if let Some(status) = child.try_wait().map_err(|e| ReconError::External {
            reason: e.to_string(),
            stderr: String::new(),
        })? {
            let err = reader.join().unwrap_or_default();
            if status.success() {
                return Ok(());
            }
            return Err(ReconError::External {
                reason: format!("{what} command {args:?} failed with {status}"),
                stderr: err,
            });
        }
        if started.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            return Err(ReconError::External {
                reason: format!(
                    "{what} command {args:?} timed out after {:.0} s",
                    timeout.as_secs_f64()
                ),
                stderr: reader.join().unwrap_or_default(),
            });
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Runs external trainers and renderers.
#[derive(Debug, Clone)]
pub struct ExternalReconstructor {
    pub config: ExternalConfig,
}

/// A model that lives in the external tool's output directory.
pub struct ExternalModel {
    config: ExternalConfig,
    data: PathBuf,
    work: PathBuf,
    name: String,
}

impl ExternalReconstructor {
    /// [`Reconstructor::fit`], giving the model itself (for [`ExternalModel::render_many`]'s errors).
    pub fn fit_external(
        &self,
        views: &[View],
        control: &JobControl,
    ) -> Result<ExternalModel, ReconError> {
        if views.len() < 2 {
            return Err(ReconError::TooFewCaptures { got: views.len() });
        }
        let stamp = format!("{}-{}", std::process::id(), crate::unix_seconds().to_bits());
        let root = self.config.work_dir.join(format!("segment-{stamp}"));
        let (data, work) = (root.join("data"), root.join("work"));
        export_dataset(views, &data)?;
        std::fs::create_dir_all(&work).map_err(io(&work))?;
        control.set_progress(0.1);
        let subst = [
            ("{data}", data.display().to_string()),
            ("{work}", work.display().to_string()),
        ];
        run(
            &self.config.train,
            &subst,
            Duration::from_secs_f64(self.config.timeout_s),
            "train",
        )?;
        control.set_progress(1.0);
        Ok(ExternalModel {
            config: self.config.clone(),
            data,
            work,
            name: format!("external:{}", self.config.name),
        })
    }
}

impl Reconstructor for ExternalReconstructor {
    fn name(&self) -> &str {
        &self.config.name
    }

    fn fit(&self, views: &[View], control: &JobControl) -> Result<Box<dyn SceneModel>, ReconError> {
        Ok(Box::new(self.fit_external(views, control)?))
    }

    fn load(&self, path: &Path) -> Result<Box<dyn SceneModel>, ReconError> {
        let text = std::fs::read_to_string(path).map_err(io(path))?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| ReconError::File {
            path: path.into(),
            reason: e.to_string(),
        })?;
        let get = |k: &str| {
            v[k].as_str()
                .map(PathBuf::from)
                .ok_or_else(|| ReconError::File {
                    path: path.into(),
                    reason: format!("no {k}"),
                })
        };
        Ok(Box::new(ExternalModel {
            config: self.config.clone(),
            data: self.inside_work_dir(path, "data", get("data")?)?,
            work: self.inside_work_dir(path, "work", get("work")?)?,
            name: format!("external:{}", self.config.name),
        }))
    }
}

impl ExternalReconstructor {
    /// A folder a model file names, if it is one this backend made: inside
    /// `work_dir`, links resolved. A model file is data, and its folders go
    /// into the render command's arguments (a trainer's config there, e.g.
    /// nerfstudio's `config.yml`, can itself run code).
    fn inside_work_dir(
        &self,
        model: &Path,
        key: &str,
        folder: PathBuf,
    ) -> Result<PathBuf, ReconError> {
        let root = &self.config.work_dir;
        let file = |reason: String| ReconError::File {
            path: model.into(),
            reason,
        };
        let real_root = root.canonicalize().map_err(|e| {
            file(format!("recon.external.work_dir {} cannot be opened ({e}), so its {key} folder cannot be checked", root.display()))
        })?;
        let real = folder.canonicalize().map_err(|e| {
            file(format!(
                "its {key} folder {} cannot be opened: {e}",
                folder.display()
            ))
        })?;
        if !real.starts_with(&real_root) {
            return Err(file(format!(
                "its {key} folder {} is outside recon.external.work_dir {}: this backend makes its folders there, so the file was not written by it and is not used",
                folder.display(),
                root.display()
            )));
        }
        Ok(folder)
    }
}

impl ExternalModel {
    /// Renders several poses in one run of the render command.
    pub fn render_many(
        &self,
        poses: &[Isometry3<f64>],
        k: &CameraIntrinsics,
    ) -> Result<Vec<Vec<u8>>, ReconError> {
        // One folder per call, unique even for concurrent calls of one process
        // (the page renders on several threads), removed however the call ends.
        static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let req = self.work.join(format!(
            "request-{}-{}-{n}",
            crate::unix_seconds().to_bits(),
            std::process::id()
        ));
        let _cleanup = RemoveOnDrop(req.clone());
        let renders = req.join("renders");
        std::fs::create_dir_all(&renders).map_err(io(&renders))?;
        let frames = poses
            .iter()
            .enumerate()
            .map(|(i, p)| Frame {
                file_path: format!("renders/frame_{i:04}.png"),
                transform_matrix: transform_matrix(p),
                roi_mask_path: None,
            })
            .collect();
        let poses_file = req.join("render_poses.json");
        std::fs::write(
            &poses_file,
            serde_json::to_string_pretty(&transforms_for(k, frames)).unwrap(),
        )
        .map_err(io(&poses_file))?;
        let vfov = 2.0 * (k.height as f64 / (2.0 * k.fy)).atan().to_degrees();
        let (dx, dy) = (k.cx - k.width as f64 / 2.0, k.cy - k.height as f64 / 2.0);
        if dx.abs() > 0.5 || dy.abs() > 0.5 || (k.fx - k.fy).abs() > 0.5 {
            static SAID: std::sync::Once = std::sync::Once::new();
            SAID.call_once(|| {
                tracing::warn!(
                    "camera_path.json carries only a vertical field of view: nerfstudio renders it with the principal point at the image centre and fx = fy, so its renders of this camera (principal point {dx:+.1}, {dy:+.1} px off centre, fx {:.1}, fy {:.1}) come out shifted; render_poses.json carries the full intrinsics",
                    k.fx, k.fy
                )
            });
        }
        let camera_path = serde_json::json!({
            "camera_type": "perspective", "render_height": k.height, "render_width": k.width, "fps": 1, "seconds": poses.len(),
            "camera_path": poses.iter().map(|p| serde_json::json!({"camera_to_world": transform_matrix(p).iter().flatten().collect::<Vec<_>>(), "fov": vfov, "aspect": k.width as f64 / k.height as f64})).collect::<Vec<_>>(),
        });
        let cp_file = req.join("camera_path.json");
        std::fs::write(&cp_file, camera_path.to_string()).map_err(io(&cp_file))?;
        let subst = [
            ("{data}", self.data.display().to_string()),
            ("{work}", self.work.display().to_string()),
            ("{poses}", poses_file.display().to_string()),
            ("{camera_path}", cp_file.display().to_string()),
            ("{renders}", renders.display().to_string()),
            ("{width}", k.width.to_string()),
            ("{height}", k.height.to_string()),
        ];
        run(
            &self.config.render,
            &subst,
            Duration::from_secs_f64(self.config.timeout_s),
            "render",
        )?;
        let mut files: Vec<PathBuf> = std::fs::read_dir(&renders)
            .map_err(io(&renders))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "png"))
            .collect();
        files.sort();
        if files.len() != poses.len() {
            let jpegs = std::fs::read_dir(&renders)
                .map(|d| {
                    d.filter_map(|e| e.ok())
                        .filter(|e| {
                            e.path().extension().is_some_and(|x| {
                                x.eq_ignore_ascii_case("jpg") || x.eq_ignore_ascii_case("jpeg")
                            })
                        })
                        .count()
                })
                .unwrap_or(0);
            let hint = if jpegs > 0 {
                format!(
                    "; it wrote {jpegs} JPEGs instead: ask it for PNG (ns-render: --image-format png), lossless like the captures they are scored against"
                )
            } else {
                String::new()
            };
            return Err(ReconError::External {
                reason: format!(
                    "the render command left {} PNGs in {} for {} poses{hint}",
                    files.len(),
                    renders.display(),
                    poses.len()
                ),
                stderr: String::new(),
            });
        }
        files
            .iter()
            .map(|f| {
                let (w, h, ch, data) =
                    crate::imageio::read_png(f).map_err(|e| ReconError::File {
                        path: f.clone(),
                        reason: format!("{e:#}"),
                    })?;
                if (w, h, ch) != (k.width, k.height, 3) {
                    return Err(ReconError::External {
                        reason: format!(
                            "{} is {w}×{h} with {ch} channels, want {}×{} rgb",
                            f.display(),
                            k.width,
                            k.height
                        ),
                        stderr: String::new(),
                    });
                }
                Ok(data)
            })
            .collect()
    }
}

/// Removes a temporary folder when dropped.
struct RemoveOnDrop(PathBuf);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        if let Err(e) = std::fs::remove_dir_all(&self.0) {
            if e.kind() != std::io::ErrorKind::NotFound {
                tracing::warn!(folder = %self.0.display(), error = %e, "a temporary render folder could not be removed");
            }
        }
    }
}

impl SceneModel for ExternalModel {
    fn backend(&self) -> &str {
        &self.name
    }

    fn render(&self, world_from_camera: &Isometry3<f64>, k: &CameraIntrinsics) -> Rendered {
        self.render_all(std::slice::from_ref(world_from_camera), k)
            .remove(0)
    }

    /// One run of the render command for all the poses.
    fn render_all(&self, poses: &[Isometry3<f64>], k: &CameraIntrinsics) -> Vec<Rendered> {
        let n = (k.width * k.height) as usize;
        match self.render_many(poses, k) {
            Ok(images) => images
                .into_iter()
                .map(|rgb| Rendered {
                    width: k.width,
                    height: k.height,
                    rgb,
                    depth: vec![0.0; n],
                    opacity: vec![1.0; n],
                })
                .collect(),
            Err(e) => {
                // The trait has no error path for renders: say so loudly and return black, which scores as the failure it is.
                tracing::error!(error = %e, "external render failed");
                poses
                    .iter()
                    .map(|_| Rendered {
                        width: k.width,
                        height: k.height,
                        rgb: vec![0; n * 3],
                        depth: vec![0.0; n],
                        opacity: vec![0.0; n],
                    })
                    .collect()
            }
        }
    }

    fn save(&self, path: &Path) -> Result<(), ReconError> {
        let v = serde_json::json!({"backend": self.name, "data": self.data, "work": self.work});
        std::fs::write(path, v.to_string()).map_err(io(path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(a: &[&str]) -> Vec<String> {
        a.iter().map(|s| s.to_string()).collect()
    }

    fn config(work_dir: PathBuf, render: &[&str]) -> ExternalConfig {
        ExternalConfig {
            name: "t".into(),
            train: args(&["true"]),
            render: args(render),
            work_dir,
            timeout_s: 10.0,
        }
    }

    #[test]
    fn a_placeholder_inside_a_shell_script_is_refused_and_one_passed_as_an_argument_is_not() {
        let refused = [
            &["sh", "-c", "ns-render --load-config {work}/x.yml"][..],
            &["/bin/bash", "-ec", "render {renders}"],
            &[
                "env",
                "A=1",
                "dash",
                "-o",
                "pipefail",
                "-c",
                "x {camera_path}",
            ],
            &["busybox", "sh", "-c", "x {data}"],
            &["zsh", "--norc", "-c", "x {poses}"],
        ];
        for t in refused {
            let e = check_template("render", &args(t)).unwrap_err();
            assert!(
                e.contains("\"$1\"") && e.contains("recon.external.render"),
                "{t:?}: {e}"
            );
        }
        let allowed = [
            &[
                "sh",
                "-c",
                "ns-render --load-config \"$1\"/*/x.yml --output-path \"$2\"",
                "sh",
                "{work}",
                "{renders}",
            ][..],
            &[
                "python3",
                "run.py",
                "--load_snapshot",
                "{work}/snapshot.ingp",
            ],
            &["sh", "/opt/render.sh", "{work}"],
            &["python3", "-c", "import sys; print(sys.argv[1])", "{work}"],
        ];
        for t in allowed {
            check_template("render", &args(t)).unwrap_or_else(|e| panic!("{t:?}: {e}"));
        }
        assert!(config("/tmp".into(), &[])
            .check()
            .unwrap_err()
            .contains("is empty"));
    }

    #[test]
    fn a_shell_script_with_a_path_in_it_never_runs() {
        let dir = std::env::temp_dir().join(format!("prefview-ext-sh-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mark = dir.join("ran");
        // A work folder named to break out of the script, as a model file could name it.
        let script = format!("touch {}; echo {{work}}", mark.display());
        let e = run(
            &args(&["sh", "-c", &script]),
            &[("{work}", "/x;id;#".into())],
            Duration::from_secs(5),
            "render",
        )
        .unwrap_err();
        assert!(matches!(e, ReconError::External { .. }), "{e}");
        assert!(!mark.exists(), "the script ran");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_model_file_naming_folders_outside_the_work_dir_is_not_loaded() {
        let root = std::env::temp_dir().join(format!("prefview-ext-load-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let work_dir = root.join("recon");
        let (data, work) = (
            work_dir.join("segment-1/data"),
            work_dir.join("segment-1/work"),
        );
        std::fs::create_dir_all(&data).unwrap();
        std::fs::create_dir_all(&work).unwrap();
        let outside = root.join("elsewhere");
        std::fs::create_dir_all(&outside).unwrap();
        let backend = ExternalReconstructor {
            config: config(work_dir.clone(), &["true"]),
        };
        let model = root.join("model.json");
        let write = |d: &Path, w: &Path| {
            std::fs::write(
                &model,
                serde_json::json!({"data": d, "work": w}).to_string(),
            )
            .unwrap()
        };
        write(&data, &work);
        backend.load(&model).expect("its own folders load");
        for (d, w) in [
            (data.clone(), outside.clone()),
            (
                data.clone(),
                work_dir.join("segment-1/work/../../../elsewhere"),
            ),
            (PathBuf::from("/x;id>/tmp/p;#"), work.clone()),
        ] {
            write(&d, &w);
            let e = backend.load(&model).err().expect("refused").to_string();
            assert!(e.contains("model.json"), "{e}");
        }
        write(&data, &outside);
        let e = backend.load(&model).err().unwrap().to_string();
        assert!(e.contains("outside recon.external.work_dir"), "{e}");
        let _ = std::fs::remove_dir_all(&root);
    }
}
