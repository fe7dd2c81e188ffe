//! The 3DGS PLY of the reference implementation (graphdeco-inria
//! `GaussianModel.save_ply`): binary little-endian floats `x y z nx ny nz
//! f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3`, stored as the optimiser
//! holds them — opacity as a logit, scales as logs, the quaternion w x y z
//! unnormalised — and `f_rest` channel-major (all red coefficients, then
//! green, then blue). Splat viewers open it as any 3DGS file.
//!
//! The reader takes files of any SH degree and keeps degree 0–1.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

use super::raster::{Gaussian, MEAN, OPACITY, P, ROT, SCALE, SH};

/// Property names in file order (degree 1: three `f_rest` per channel).
pub fn property_names() -> Vec<String> {
    let mut names: Vec<String> = ["x", "y", "z", "nx", "ny", "nz"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    names.extend((0..3).map(|i| format!("f_dc_{i}")));
    names.extend((0..9).map(|i| format!("f_rest_{i}")));
    names.push("opacity".into());
    names.extend((0..3).map(|i| format!("scale_{i}")));
    names.extend((0..4).map(|i| format!("rot_{i}")));
    names
}

fn row(g: &Gaussian) -> Vec<f32> {
    let mut r = vec![g[MEAN], g[MEAN + 1], g[MEAN + 2], 0.0, 0.0, 0.0];
    r.extend((0..3).map(|c| g[SH + c]));
    for c in 0..3 {
        for k in 1..4 {
            r.push(g[SH + 3 * k + c]);
        }
    }
    r.push(g[OPACITY]);
    r.extend((0..3).map(|a| g[SCALE + a]));
    r.extend((0..4).map(|a| g[ROT + a]));
    r
}

/// Writes the Gaussians to `path`, with the background colour behind them as a comment.
pub fn write(path: &Path, gaussians: &[Gaussian], background: [f32; 3]) -> std::io::Result<()> {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment PrefView 3D Gaussian splatting, SH degree 1, base_link metres\ncomment background {} {} {}\nelement vertex {}\n",
        background[0],
        background[1],
        background[2],
        gaussians.len()
    );
    for n in property_names() {
        header += &format!("property float {n}\n");
    }
    header += "end_header\n";
    out.write_all(header.as_bytes())?;
    for g in gaussians {
        for v in row(g) {
            out.write_all(&v.to_le_bytes())?;
        }
    }
    out.flush()
}

fn bad(msg: String) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::InvalidData, msg)
}

/// Reads a 3DGS PLY (binary little-endian, float properties), and the
/// background colour where PrefView wrote one.
pub fn read(path: &Path) -> std::io::Result<(Vec<Gaussian>, Option<[f32; 3]>)> {
    let file = std::fs::File::open(path)?;
    let len = file.metadata()?.len();
    let mut r = BufReader::new(file);
    let mut header = 0u64;
    let mut line = String::new();
    let mut names: Vec<String> = Vec::new();
    let mut count: Option<usize> = None;
    let mut first = true;
    let mut background = None;
    loop {
        line.clear();
        let got = r.read_line(&mut line)?;
        if got == 0 {
            return Err(bad("the header has no end_header line".into()));
        }
        header += got as u64;
        let l = line.trim_end();
        if first {
            if l != "ply" {
                return Err(bad("not a PLY file (it does not start with \"ply\")".into()));
            }
            first = false;
            continue;
        }
        let words: Vec<&str> = l.split_whitespace().collect();
        match words.as_slice() {
            ["format", f, _] if *f != "binary_little_endian" => {
                return Err(bad(format!(
                    "PLY format {f}: a 3DGS file is binary_little_endian"
                )))
            }
            ["element", "vertex", n] => {
                count = Some(n.parse().map_err(|_| bad(format!("vertex count {n:?}")))?)
            }
            ["element", other, _] => {
                return Err(bad(format!(
                    "element {other:?}: a 3DGS file has vertices only"
                )))
            }
            ["property", "float", name] => names.push(name.to_string()),
            ["property", ty, name] => {
                return Err(bad(format!(
                    "property {name} is {ty}: a 3DGS file has float properties only"
                )))
            }
            ["comment", "background", r, g, b] => {
                let c: Vec<f32> = [r, g, b].iter().filter_map(|v| v.parse().ok()).collect();
                if c.len() == 3 {
                    background = Some([c[0], c[1], c[2]]);
                }
            }
            ["end_header"] => break,
            _ => {}
        }
    }
    let n = count.ok_or_else(|| bad("the header has no vertex element".into()))?;
    let index = |name: &str| {
        names.iter().position(|x| x == name).ok_or_else(|| {
            bad(format!(
                "the file has no {name} property; it is not a 3DGS PLY"
            ))
        })
    };
    let rest = names.iter().filter(|x| x.starts_with("f_rest_")).count();
    if rest % 3 != 0 {
        return Err(bad(format!(
            "{rest} f_rest properties: not 3 a coefficient"
        )));
    }
    let per_channel = rest / 3;
    let mut cols = [0usize; P];
    for a in 0..3 {
        cols[MEAN + a] = index(["x", "y", "z"][a])?;
        cols[SCALE + a] = index(&format!("scale_{a}"))?;
        cols[SH + a] = index(&format!("f_dc_{a}"))?;
    }
    for a in 0..4 {
        cols[ROT + a] = index(&format!("rot_{a}"))?;
    }
    cols[OPACITY] = index("opacity")?;
    // Degree-1 coefficients; absent (degree 0) ones read as zero.
    let mut rest_cols = [None; 9];
    if per_channel >= 3 {
        for c in 0..3 {
            for k in 1..4 {
                rest_cols[3 * (k - 1) + c] =
                    Some(index(&format!("f_rest_{}", c * per_channel + k - 1))?);
            }
        }
    }
    let stride = names.len() * 4;
    // The count is the file's word: bound it by the bytes that follow the
    // header before anything is allocated for it.
    let body = len.saturating_sub(header);
    if (n as u128) * (stride as u128) > body as u128 {
        return Err(bad(format!(
            "the header says {n} vertices of {stride} bytes, but the file holds {body} bytes after its header: it is cut short or its vertex count is wrong"
        )));
    }
    let mut buf = vec![0u8; stride];
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        r.read_exact(&mut buf)
            .map_err(|_| bad(format!("the file ends at vertex {i} of {n}")))?;
        let f = |col: usize| f32::from_le_bytes(buf[col * 4..col * 4 + 4].try_into().unwrap());
        let mut g: Gaussian = [0.0; P];
        for (p, &col) in cols.iter().enumerate() {
            if !(SH + 3..P).contains(&p) {
                g[p] = f(col);
            }
        }
        for (j, col) in rest_cols.iter().enumerate() {
            if let Some(col) = col {
                g[SH + 3 + j] = f(*col);
            }
        }
        if g.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("vertex {i} has a value that is not finite")));
        }
        out.push(g);
    }
    Ok((out, background))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_vertex_count_the_file_cannot_hold_is_refused_before_anything_is_allocated() {
        let dir = std::env::temp_dir().join(format!("prefview-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("g.ply");
        let mut g: Gaussian = [0.0; P];
        g[ROT] = 1.0;
        write(&path, &[g, g], [0.5; 3]).unwrap();
        assert_eq!(read(&path).unwrap().0.len(), 2);
        let bytes = std::fs::read(&path).unwrap();
        let end = b"end_header\n";
        let at = bytes.windows(end.len()).position(|w| w == end).unwrap() + end.len();
        let header = std::str::from_utf8(&bytes[..at]).unwrap();
        assert!(header.contains("element vertex 2\n"), "{header}");
        // A count of 10^15 in a file of two vertices: refused, not a
        // petabyte's allocation.
        let mut forged = header
            .replacen("element vertex 2\n", "element vertex 1000000000000000\n", 1)
            .into_bytes();
        forged.extend_from_slice(&bytes[at..]);
        std::fs::write(&path, &forged).unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(
            e.contains("1000000000000000 vertices") && e.contains("cut short"),
            "{e}"
        );
        // One byte short of its second vertex: refused the same way.
        std::fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(e.contains("2 vertices") && e.contains("cut short"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
