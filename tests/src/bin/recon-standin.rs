//! A stand-in for an external trainer (nerfstudio, instant-ngp), for tests:
//! `train --data D --work W` keeps the dataset; `render --work W --poses P
//! --renders R --plane-z Z` renders each requested pose by reprojecting the
//! training images onto the plane z = Z. Written from the file formats alone
//! (OpenGL camera-to-world, pixel centres at +0.5), independently of the
//! exporter, so that a wrong axis or pose convention shows as a bad render.
//! `train ... --unflip` stands for an exporter without the OpenCV → OpenGL
//! axis flip: every pose it reads is flipped back (diag(1, −1, −1) on the
//! camera axes), which a test requires to ruin the renders.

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
/// A training view: camera-to-world and (width, height, rgb8).
type TrainView = (M4, (u32, u32, Vec<u8>));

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
            if std::env::var_os("STANDIN_FAIL").is_some() {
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
        "render" => {
            let work = PathBuf::from(arg("--work"));
            let data = PathBuf::from(
                read_json(&work.join("model.json"))["data"]
                    .as_str()
                    .unwrap(),
            );
            let unflip = read_json(&work.join("model.json"))["unflip"]
                .as_bool()
                .unwrap_or(false);
            // Camera-to-world as the exporter wrote it, or, for --unflip, as an
            // exporter that forgot the axis flip would have.
            let pose = |v: &serde_json::Value| {
                let mut m = matrix(v);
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
            let (fx, fy, cx, cy) = (
                t["fl_x"].as_f64().unwrap(),
                t["fl_y"].as_f64().unwrap(),
                t["cx"].as_f64().unwrap(),
                t["cy"].as_f64().unwrap(),
            );
            let train: Vec<TrainView> = t["frames"]
                .as_array()
                .unwrap()
                .iter()
                .map(|f| {
                    (
                        pose(&f["transform_matrix"]),
                        read_png(&data.join(f["file_path"].as_str().unwrap())),
                    )
                })
                .collect();
            let req = read_json(Path::new(&arg("--poses")));
            let (w, h) = (
                req["w"].as_u64().unwrap() as usize,
                req["h"].as_u64().unwrap() as usize,
            );
            let out_dir = PathBuf::from(arg("--renders"));
            for (n, f) in req["frames"].as_array().unwrap().iter().enumerate() {
                let c2w = pose(&f["transform_matrix"]);
                // Nearest training camera by viewing direction (the -z column in OpenGL).
                let fwd = |m: &M4| [-m[0][2], -m[1][2], -m[2][2]];
                let want = fwd(&c2w);
                // Training views ordered by how close their direction is; the first that sees a point colours it.
                let mut order: Vec<&TrainView> = train.iter().collect();
                order.sort_by(|a, b| {
                    let da: f64 = (0..3).map(|i| fwd(&a.0)[i] * want[i]).sum();
                    let db: f64 = (0..3).map(|i| fwd(&b.0)[i] * want[i]).sum();
                    db.total_cmp(&da)
                });
                let mut img = vec![0u8; w * h * 3];
                for v in 0..h {
                    for u in 0..w {
                        // OpenGL camera: x right, y up, looking down -z.
                        let d = [
                            (u as f64 + 0.5 - cx) / fx,
                            -(v as f64 + 0.5 - cy) / fy,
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
                        for (tm, (tw, th, timg)) in &order {
                            // Into the training camera: R^T (p - t).
                            let q: Vec<f64> = (0..3)
                                .map(|c| (0..3).map(|r| tm[r][c] * (p[r] - tm[r][3])).sum())
                                .collect();
                            if q[2] >= 0.0 {
                                continue;
                            }
                            let (tu, tv) =
                                (cx + fx * q[0] / -q[2] - 0.5, cy - fy * q[1] / -q[2] - 0.5);
                            let (iu, iv) = (tu.round() as i64, tv.round() as i64);
                            if iu >= 0 && iv >= 0 && (iu as u32) < *tw && (iv as u32) < *th {
                                let si = (iv as usize * *tw as usize + iu as usize) * 3;
                                img[(v * w + u) * 3..(v * w + u) * 3 + 3]
                                    .copy_from_slice(&timg[si..si + 3]);
                                break;
                            }
                        }
                    }
                }
                let p = out_dir.join(format!("frame_{n:04}.png"));
                let mut e = png::Encoder::new(
                    BufWriter::new(File::create(&p).unwrap()),
                    w as u32,
                    h as u32,
                );
                e.set_color(png::ColorType::Rgb);
                e.set_depth(png::BitDepth::Eight);
                e.write_header().unwrap().write_image_data(&img).unwrap();
            }
        }
        "hang" => std::thread::sleep(std::time::Duration::from_secs(3600)),
        other => {
            eprintln!("usage: recon-standin train|render ... (got {other:?})");
            std::process::exit(2);
        }
    }
}
