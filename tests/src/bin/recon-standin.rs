//! A stand-in for an external trainer (nerfstudio, instant-ngp), for tests:
//! `train --data D --work W` keeps the dataset; `render --work W --poses P
//! --renders R --plane-z Z` renders each requested pose by reprojecting the
//! training images onto the plane z = Z. Written from the file formats alone
//! (OpenGL camera-to-world, pixel centres at +0.5), independently of the
//! exporter, so that a wrong axis or pose convention shows as a bad render.
//! `train ... --unflip` stands for an exporter without the OpenCV → OpenGL
//! axis flip: every pose it reads is flipped back (diag(1, −1, −1) on the
//! camera axes), which a test requires to ruin the renders.
//!
//! It reads the files as nerfstudio 1.1.5 does where nerfstudio is strict:
//! a frame's `mask_path` marks the pixels to train on (0 = never sampled,
//! `nerfstudio/data/pixel_samplers.py`), so masked-out pixels colour nothing;
//! `render-camera-path --camera-path C --renders R` renders `camera_path.json`
//! as `ns-render camera-path` reads it (`camera_to_world` a flattened 4×4,
//! row-major; the focal length from the vertical `fov` in degrees and
//! `render_height`; the principal point at the image centre) and names the
//! images `00000.png`, …, or `00000.jpg`, … with `--jpeg` (ns-render's
//! default format, which the learner must refuse by name).

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

fn arg(name: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    let i = args
        .iter()
        .position(|a| a == name)
        .unwrap_or_else(|| panic!("missing {name}"));
    args[i + 1].clone()
}

type M4 = [[f64; 4]; 4];
/// A training view: camera-to-world, (width, height, rgb8) and the pixels
/// it may colour (nerfstudio's mask: nonzero = trained on).
type TrainView = (M4, (u32, u32, Vec<u8>), Option<Vec<u8>>);

/// Pinhole intrinsics fx, fy, cx, cy and the image size w, h.
struct Pinhole {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    w: usize,
    h: usize,
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(
        &std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())),
    )
    .unwrap()
}

fn matrix(v: &serde_json::Value) -> M4 {
    let mut m = [[0.0; 4]; 4];
    for r in 0..4 {
        for c in 0..4 {
            m[r][c] = v[r][c].as_f64().unwrap();
        }
    }
    m
}

fn read_png(p: &Path) -> (u32, u32, Vec<u8>) {
    let mut d = png::Decoder::new(std::io::BufReader::new(File::open(p).unwrap()))
        .read_info()
        .unwrap();
    let mut buf = vec![0; d.output_buffer_size().unwrap()];
    let info = d.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

fn main() {
    let mode = std::env::args().nth(1).unwrap_or_default();
    match mode.as_str() {
        "train" => {
            let (data, work) = (PathBuf::from(arg("--data")), PathBuf::from(arg("--work")));
            if std::env::args().any(|a| a == "--fail") {
                eprintln!("standin: CUDA out of memory (simulated)");
                std::process::exit(3);
            }
            let unflip = std::env::args().any(|a| a == "--unflip");
            std::fs::write(
                work.join("model.json"),
                serde_json::json!({"data": data, "unflip": unflip}).to_string(),
            )
            .unwrap();
        }
        "render" | "render-camera-path" => {
            let work = PathBuf::from(arg("--work"));
            let model = read_json(&work.join("model.json"));
            let data = PathBuf::from(model["data"].as_str().unwrap());
            let unflip = model["unflip"].as_bool().unwrap_or(false);
            // Camera-to-world as the exporter wrote it, or, for --unflip, as an
            // exporter that forgot the axis flip would have.
            let pose = |mut m: M4| {
                if unflip {
                    for row in m.iter_mut().take(3) {
                        row[1] = -row[1];
                        row[2] = -row[2];
                    }
                }
                m
            };
            let t = read_json(&data.join("transforms.json"));
            let plane_z: f64 = arg("--plane-z").parse().unwrap();
            let train_k = Pinhole {
                fx: t["fl_x"].as_f64().unwrap(),
                fy: t["fl_y"].as_f64().unwrap(),
                cx: t["cx"].as_f64().unwrap(),
                cy: t["cy"].as_f64().unwrap(),
                w: t["w"].as_u64().unwrap() as usize,
                h: t["h"].as_u64().unwrap() as usize,
            };
            let train: Vec<TrainView> = t["frames"]
                .as_array()
                .unwrap()
                .iter()
                .map(|f| {
                    let mask = f["mask_path"].as_str().map(|m| read_png(&data.join(m)).2);
                    (
                        pose(matrix(&f["transform_matrix"])),
                        read_png(&data.join(f["file_path"].as_str().unwrap())),
                        mask,
                    )
                })
                .collect();
            let out_dir = PathBuf::from(arg("--renders"));
            // The requested views: camera-to-world, intrinsics and file name.
            let requests: Vec<(M4, Pinhole, String)> = if mode == "render" {
                let req = read_json(Path::new(&arg("--poses")));
                let k = |key: &str| req[key].as_f64().unwrap();
                req["frames"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .enumerate()
                    .map(|(n, f)| {
                        let k = Pinhole {
                            fx: k("fl_x"),
                            fy: k("fl_y"),
                            cx: k("cx"),
                            cy: k("cy"),
                            w: req["w"].as_u64().unwrap() as usize,
                            h: req["h"].as_u64().unwrap() as usize,
                        };
                        (
                            pose(matrix(&f["transform_matrix"])),
                            k,
                            format!("frame_{n:04}.png"),
                        )
                    })
                    .collect()
            } else {
                let cp = read_json(Path::new(&arg("--camera-path")));
                let (w, h) = (
                    cp["render_width"].as_u64().unwrap() as usize,
                    cp["render_height"].as_u64().unwrap() as usize,
                );
                let ext = if std::env::args().any(|a| a == "--jpeg") {
                    "jpg"
                } else {
                    "png"
                };
                cp["camera_path"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .enumerate()
                    .map(|(n, c)| {
                        let flat: Vec<f64> = c["camera_to_world"]
                            .as_array()
                            .unwrap()
                            .iter()
                            .map(|x| x.as_f64().unwrap())
                            .collect();
                        assert_eq!(flat.len(), 16, "camera_to_world is a flattened 4×4");
                        let m: M4 =
                            std::array::from_fn(|r| std::array::from_fn(|c| flat[r * 4 + c]));
                        // nerfstudio's three_js_perspective_camera_focal_length.
                        let f =
                            h as f64 / 2.0 / (c["fov"].as_f64().unwrap().to_radians() / 2.0).tan();
                        let k = Pinhole {
                            fx: f,
                            fy: f,
                            cx: w as f64 / 2.0,
                            cy: h as f64 / 2.0,
                            w,
                            h,
                        };
                        (pose(m), k, format!("{n:05}.{ext}"))
                    })
                    .collect()
            };
            for (c2w, k, name) in &requests {
                let img = reproject(&train, &train_k, c2w, k, plane_z);
                // (With --jpeg the bytes stay PNG: only the name is what is tested.)
                let p = out_dir.join(name);
                let mut e = png::Encoder::new(
                    BufWriter::new(File::create(&p).unwrap()),
                    k.w as u32,
                    k.h as u32,
                );
                e.set_color(png::ColorType::Rgb);
                e.set_depth(png::BitDepth::Eight);
                e.write_header().unwrap().write_image_data(&img).unwrap();
            }
        }
        "hang" => std::thread::sleep(std::time::Duration::from_secs(3600)),
        other => {
            eprintln!(
                "usage: recon-standin train|render|render-camera-path|hang ... (got {other:?})"
            );
            std::process::exit(2);
        }
    }
}

/// Renders the view `c2w`, `k` by reprojecting the training images onto the
/// plane z = `plane_z`: each pixel takes the colour of the first training
/// view, nearest by viewing direction, that sees the plane point and may
/// colour it.
fn reproject(train: &[TrainView], tk: &Pinhole, c2w: &M4, k: &Pinhole, plane_z: f64) -> Vec<u8> {
    // Viewing direction: the -z column in OpenGL.
    let fwd = |m: &M4| [-m[0][2], -m[1][2], -m[2][2]];
    let want = fwd(c2w);
    let mut order: Vec<&TrainView> = train.iter().collect();
    order.sort_by(|a, b| {
        let da: f64 = (0..3).map(|i| fwd(&a.0)[i] * want[i]).sum();
        let db: f64 = (0..3).map(|i| fwd(&b.0)[i] * want[i]).sum();
        db.total_cmp(&da)
    });
    let (w, h) = (k.w, k.h);
    let mut img = vec![0u8; w * h * 3];
    for v in 0..h {
        for u in 0..w {
            // OpenGL camera: x right, y up, looking down -z.
            let d = [
                (u as f64 + 0.5 - k.cx) / k.fx,
                -(v as f64 + 0.5 - k.cy) / k.fy,
                -1.0,
            ];
            let dw: Vec<f64> = (0..3)
                .map(|r| c2w[r][0] * d[0] + c2w[r][1] * d[1] + c2w[r][2] * d[2])
                .collect();
            let o = [c2w[0][3], c2w[1][3], c2w[2][3]];
            if dw[2].abs() < 1e-9 {
                continue;
            }
            let s = (plane_z - o[2]) / dw[2];
            let p = [o[0] + s * dw[0], o[1] + s * dw[1], o[2] + s * dw[2]];
            for (tm, (tw, th, timg), tmask) in &order {
                // Into the training camera: R^T (p - t).
                let q: Vec<f64> = (0..3)
                    .map(|c| (0..3).map(|r| tm[r][c] * (p[r] - tm[r][3])).sum())
                    .collect();
                if q[2] >= 0.0 {
                    continue;
                }
                let (tu, tv) = (
                    tk.cx + tk.fx * q[0] / -q[2] - 0.5,
                    tk.cy - tk.fy * q[1] / -q[2] - 0.5,
                );
                let (iu, iv) = (tu.round() as i64, tv.round() as i64);
                if iu >= 0 && iv >= 0 && (iu as u32) < *tw && (iv as u32) < *th {
                    let pi = iv as usize * *tw as usize + iu as usize;
                    if tmask.as_ref().is_some_and(|m| m[pi] == 0) {
                        continue;
                    }
                    img[(v * w + u) * 3..(v * w + u) * 3 + 3]
                        .copy_from_slice(&timg[pi * 3..pi * 3 + 3]);
                    break;
                }
            }
        }
    }
    img
}
