//! PrefView's reconstruction library on its own: fit a segment of views,
//! render a pose none of them saw, score it against the truth, save the
//! model and load it back.
//!
//! ```text
//! cargo run -p recon --example fit_and_render [-- --backend gaussians] [-- OUT_DIR]
//! ```
//!
//! The views are ray-traced here from a small scene (a checkered tile with a
//! raised block on a grey table, 0.25 m from eight cameras on an orbit), so
//! it needs no cell, no files and no network. A PrefView session gives
//! `recon` its captures instead ([`recon::views_from_captures`]).

use std::path::PathBuf;
use std::time::Instant;

use geometry::{look_at, orbit_eye, CameraIntrinsics};
use nalgebra::{Isometry3, Point3, Vector3};
use recon::gaussians::GaussianReconstructor;
use recon::grid::GridReconstructor;
use recon::{JobControl, Reconstructor, View};

const K: CameraIntrinsics = CameraIntrinsics {
    width: 96,
    height: 72,
    fx: 90.0,
    fy: 90.0,
    cx: 48.0,
    cy: 36.0,
};

/// The block: a 30 mm square, 20 mm tall, on the tile's centre.
const BLOCK: ([f64; 3], [f64; 3]) = ([-0.015, -0.015, 0.0], [0.015, 0.015, 0.02]);

/// The colour the scene shows along one ray: the block's faces shaded by
/// their normal, the tile's 10 mm checker, the table's grey.
fn shade(origin: Point3<f64>, dir: Vector3<f64>) -> [u8; 3] {
    // The block, by slabs: the entry distance and the axis it entered on.
    let (mut near, mut far, mut axis) = (f64::NEG_INFINITY, f64::INFINITY, 0);
    for a in 0..3 {
        let (lo, hi) = (BLOCK.0[a], BLOCK.1[a]);
        if dir[a].abs() < 1e-12 {
            if origin[a] < lo || origin[a] > hi {
                near = f64::INFINITY;
            }
            continue;
        }
        let (t0, t1) = ((lo - origin[a]) / dir[a], (hi - origin[a]) / dir[a]);
        let (t0, t1) = (t0.min(t1), t0.max(t1));
        if t0 > near {
            near = t0;
            axis = a;
        }
        far = far.min(t1);
    }
    let table = if dir.z < 0.0 {
        -origin.z / dir.z
    } else {
        f64::INFINITY
    };
    if near <= far && near > 0.0 && near <= table {
        return [[200, 60, 40], [60, 170, 60], [230, 210, 90]][axis];
    }
    if table.is_finite() {
        let p = origin + dir * table;
        if p.x.abs() < 0.05 && p.y.abs() < 0.05 {
            let on = ((p.x / 0.01).floor() as i64 + (p.y / 0.01).floor() as i64).rem_euclid(2) == 0;
            return if on { [240, 140, 30] } else { [30, 60, 170] };
        }
        return [120, 120, 120];
    }
    [0, 0, 0]
}

/// The scene seen from `pose`: one ray per pixel centre.
fn truth(pose: &Isometry3<f64>) -> Vec<u8> {
    let mut rgb = Vec::with_capacity((K.width * K.height * 3) as usize);
    for v in 0..K.height {
        for u in 0..K.width {
            let (o, d) = K.ray(pose, u as f64 + 0.5, v as f64 + 0.5);
            rgb.extend_from_slice(&shade(o, d));
        }
    }
    rgb
}

fn camera(azimuth_deg: f64, elevation_deg: f64) -> Isometry3<f64> {
    let target = Point3::new(0.0, 0.0, 0.01);
    look_at(orbit_eye(target, 0.25, azimuth_deg, elevation_deg), target)
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1).peekable();
    let mut backend: Box<dyn Reconstructor> = Box::new(GridReconstructor::default());
    let mut out = std::env::temp_dir().join("prefview-recon-example");
    while let Some(a) = args.next() {
        match a.as_str() {
            "--backend" => match args.next().as_deref() {
                Some("grid") => backend = Box::new(GridReconstructor::default()),
                Some("gaussians") => backend = Box::new(GaussianReconstructor::default()),
                other => anyhow::bail!(
                    "--backend {}: the built-in backends are grid and gaussians",
                    other.unwrap_or("(nothing)")
                ),
            },
            _ => out = PathBuf::from(a),
        }
    }
    std::fs::create_dir_all(&out)?;

    // A segment: eight views on an orbit, as an exploration segment's captures.
    let views: Vec<View> = (0..8)
        .map(|i| {
            let pose = camera(i as f64 * 45.0, 55.0);
            View {
                rgb: truth(&pose),
                mask: None,
                world_from_camera: pose,
                intrinsics: K,
            }
        })
        .collect();
    let started = Instant::now();
    let model = backend.fit(&views, &JobControl::default())?;
    println!(
        "fitted {} views with the {} backend in {:.1} s",
        views.len(),
        backend.name(),
        started.elapsed().as_secs_f64()
    );

    // A pose between the orbit's views and above them: never seen.
    let held_out = camera(20.0, 70.0);
    let want = truth(&held_out);
    let got = model.render(&held_out, &K);
    let psnr = recon::metrics::psnr(&got.rgb, &want, None).unwrap_or(f64::INFINITY);
    let ssim = recon::metrics::ssim(&got.rgb, &want, K.width as usize, K.height as usize, None)
        .unwrap_or(1.0);
    println!("held-out view: PSNR {psnr:.2} dB, SSIM {ssim:.3}");
    recon::imageio::write_raw_png(&out.join("truth.png"), K.width, K.height, 3, &want)?;
    recon::imageio::write_raw_png(&out.join("render.png"), K.width, K.height, 3, &got.rgb)?;

    // Saved and loaded back, the model renders the same image.
    let path = out.join(format!("model.{}", backend.model_extension()));
    model.save(&path)?;
    let again = backend.load(&path)?.render(&held_out, &K);
    anyhow::ensure!(
        again.rgb == got.rgb,
        "the loaded model renders another image than the fitted one"
    );
    println!(
        "saved {} and loaded it back: the same render; truth.png and render.png beside it",
        path.display()
    );
    Ok(())
}
