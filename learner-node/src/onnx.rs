//! User-supplied ONNX networks, run on CPU with tract: LPIPS (two images in,
//! a distance out) and a CNN feature backbone (for example YOLO11 exported by
//! ultralytics). Nothing is downloaded: the user gives the file's path; where
//! no LPIPS network is given, LPIPS is reported as not available.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context};
use tract_onnx::prelude::*;

use crate::features::FeatureExtractor;

type Plan = Arc<TypedRunnableModel>;

fn load(path: &Path, inputs: &[[usize; 4]]) -> anyhow::Result<Plan> {
    let mut model = tract_onnx::onnx()
        .model_for_path(path)
        .with_context(|| format!("cannot read ONNX network {}", path.display()))?;
    for (i, shape) in inputs.iter().enumerate() {
        model = model
            .with_input_fact(i, f32::fact(shape).into())
            .with_context(|| format!("{}: cannot set input {i} to {shape:?}", path.display()))?;
    }
    let plan = model
        .into_optimized()
        .and_then(|m| m.into_runnable())
        .with_context(|| {
            format!(
                "{}: the network does not take {} input(s) of shape {inputs:?} (N, C, H, W)",
                path.display(),
                inputs.len()
            )
        })?;
    Ok(plan)
}

/// rgb8 → NCHW f32 tensor, each value `scale(byte / 255)`.
fn tensor(rgb: &[u8], w: usize, h: usize, scale: impl Fn(f32) -> f32) -> Tensor {
    tract_ndarray::Array4::from_shape_fn((1, 3, h, w), |(_, c, y, x)| {
        scale(rgb[(y * w + x) * 3 + c] as f32 / 255.0)
    })
    .into()
}

/// LPIPS from an ONNX file taking `(in0, in1)` of shape [1, 3, H, W] in [-1, 1]
/// and returning the distance (any shape; its mean is taken).
pub struct Lpips {
    plan: Plan,
    width: usize,
    height: usize,
}

impl Lpips {
    /// Loads the network for images of `width × height`.
    pub fn load(path: &Path, width: usize, height: usize) -> anyhow::Result<Self> {
        let s = [1, 3, height, width];
        Ok(Self {
            plan: load(path, &[s, s])?,
            width,
            height,
        })
    }

    /// The distance between two rgb8 images (lower is more alike).
    pub fn distance(&self, a: &[u8], b: &[u8]) -> anyhow::Result<f64> {
        let n = self.width * self.height * 3;
        if a.len() != n || b.len() != n {
            bail!(
                "LPIPS was loaded for {}×{} images, got {} and {} bytes",
                self.width,
                self.height,
                a.len(),
                b.len()
            );
        }
        let to = |img: &[u8]| tensor(img, self.width, self.height, |v| v * 2.0 - 1.0);
        let out = self.plan.run(tvec!(to(a).into(), to(b).into()))?;
        let v = out[0].to_plain_array_view::<f32>()?;
        Ok(v.iter().map(|x| *x as f64).sum::<f64>() / v.len().max(1) as f64)
    }
}

/// Observations from an ONNX CNN backbone: the image (resized to the network's
/// input, values in [0, 1]) goes in, the first output feature map [1, C, H', W']
/// is average-pooled onto a `rows × cols` grid and squashed into [-1, 1] by tanh.
pub struct OnnxFeatures {
    plan: Plan,
    input: (usize, usize),
    channels: usize,
    rows: usize,
    cols: usize,
}

impl OnnxFeatures {
    /// Loads the backbone with an input of `width × height`; observations are `[C, rows, cols]`.
    pub fn load(
        path: &Path,
        width: usize,
        height: usize,
        rows: usize,
        cols: usize,
    ) -> anyhow::Result<Self> {
        let plan = load(path, &[[1, 3, height, width]])?;
        let probe = plan.run(tvec!(tensor(
            &vec![0u8; width * height * 3],
            width,
            height,
            |v| v
        )
        .into()))?;
        let shape = probe[0].shape().to_vec();
        if shape.len() != 4 || shape[0] != 1 {
            bail!(
                "{}: the first output has shape {shape:?}; a feature map [1, C, H, W] is needed",
                path.display()
            );
        }
        Ok(Self {
            plan,
            input: (width, height),
            channels: shape[1],
            rows,
            cols,
        })
    }

    fn resize(rgb: &[u8], w: usize, h: usize, tw: usize, th: usize) -> Vec<u8> {
        let mut out = vec![0u8; tw * th * 3];
        for y in 0..th {
            for x in 0..tw {
                let (sx, sy) = ((x * w / tw).min(w - 1), (y * h / th).min(h - 1));
                out[(y * tw + x) * 3..(y * tw + x) * 3 + 3]
                    .copy_from_slice(&rgb[(sy * w + sx) * 3..(sy * w + sx) * 3 + 3]);
            }
        }
        out
    }
}

impl FeatureExtractor for OnnxFeatures {
    fn shape(&self) -> [usize; 3] {
        [self.channels, self.rows, self.cols]
    }

    fn extract(&self, rgb: &[u8], width: usize, height: usize) -> Vec<f32> {
        let (tw, th) = self.input;
        let img = if (width, height) == (tw, th) {
            rgb.to_vec()
        } else {
            Self::resize(rgb, width, height, tw, th)
        };
        let out = match self.plan.run(tvec!(tensor(&img, tw, th, |v| v).into())) {
            Ok(o) => o,
            Err(e) => {
                tracing::error!(error = %e, "ONNX feature backbone failed; returning zeros");
                return vec![0.0; self.len()];
            }
        };
        let map = out[0]
            .to_plain_array_view::<f32>()
            .expect("f32 feature map");
        let (c, fh, fw) = (map.shape()[1], map.shape()[2], map.shape()[3]);
        let mut feats = vec![0f32; c * self.rows * self.cols];
        for k in 0..c {
            for r in 0..self.rows {
                for q in 0..self.cols {
                    let (y0, y1) = (
                        r * fh / self.rows,
                        ((r + 1) * fh / self.rows).max(r * fh / self.rows + 1),
                    );
                    let (x0, x1) = (
                        q * fw / self.cols,
                        ((q + 1) * fw / self.cols).max(q * fw / self.cols + 1),
                    );
                    let mut s = 0.0f32;
                    for y in y0..y1.min(fh) {
                        for x in x0..x1.min(fw) {
                            s += map[[0, k, y, x]];
                        }
                    }
                    feats[(k * self.rows + r) * self.cols + q] =
                        (s / ((y1 - y0) * (x1 - x0)) as f32).tanh();
                }
            }
        }
        feats
    }
}

/// Small ONNX networks generated in code, for tests and examples (real
/// LPIPS or YOLO weights are the user's files; none are downloaded).
pub mod testnets {
    use prost::Message;
    use tract_onnx::pb::*;

    /// A float tensor's declaration; `-1` in a shape is the symbolic
    /// `num_points` (as SAM's decoder export declares its points).
    pub(crate) fn value(name: &str, shape: &[i64]) -> ValueInfoProto {
        let dims = shape
            .iter()
            .map(|&d| tensor_shape_proto::Dimension {
                value: Some(if d < 0 {
                    tensor_shape_proto::dimension::Value::DimParam("num_points".into())
                } else {
                    tensor_shape_proto::dimension::Value::DimValue(d)
                }),
                ..Default::default()
            })
            .collect();
        ValueInfoProto {
            name: name.into(),
            r#type: Some(TypeProto {
                value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                    elem_type: tensor_proto::DataType::Float as i32,
                    shape: Some(TensorShapeProto { dim: dims }),
                })),
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    pub(crate) fn node(
        op: &str,
        inputs: &[&str],
        output: &str,
        attrs: Vec<AttributeProto>,
    ) -> NodeProto {
        NodeProto {
            op_type: op.into(),
            name: output.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.into()],
            attribute: attrs,
            ..Default::default()
        }
    }

    pub(crate) fn ints(name: &str, v: &[i64]) -> AttributeProto {
        AttributeProto {
            name: name.into(),
            r#type: attribute_proto::AttributeType::Ints as i32,
            ints: v.to_vec(),
            ..Default::default()
        }
    }

    pub(crate) fn model(graph: GraphProto) -> Vec<u8> {
        ModelProto {
            ir_version: 7,
            opset_import: vec![OperatorSetIdProto {
                domain: String::new(),
                version: 13,
            }],
            producer_name: "prefview-tests".into(),
            graph: Some(graph),
            ..Default::default()
        }
        .encode_to_vec()
    }

    /// An LPIPS stand-in: mean squared difference of the two inputs.
    #[allow(missing_docs)]
    pub fn lpips_like(w: i64, h: i64) -> Vec<u8> {
        model(GraphProto {
            name: "lpips_like".into(),
            node: vec![
                node("Sub", &["in0", "in1"], "d", vec![]),
                node("Mul", &["d", "d"], "sq", vec![]),
                AttributeFree::reduce_mean("sq", "out"),
            ],
            input: vec![value("in0", &[1, 3, h, w]), value("in1", &[1, 3, h, w])],
            output: vec![value("out", &[1, 1, 1, 1])],
            ..Default::default()
        })
    }

    struct AttributeFree;
    impl AttributeFree {
        fn reduce_mean(input: &str, output: &str) -> NodeProto {
            let mut n = node(
                "ReduceMean",
                &[input],
                output,
                vec![ints("axes", &[1, 2, 3])],
            );
            n.attribute.push(AttributeProto {
                name: "keepdims".into(),
                r#type: attribute_proto::AttributeType::Int as i32,
                i: 1,
                ..Default::default()
            });
            n
        }
    }

    /// A tiny CNN: 3×3 convolution to 4 channels, stride 2, ReLU. Fixed weights:
    /// channel c of the output responds to colour channel c % 3 (and the last to brightness).
    pub fn tiny_cnn(w: i64, h: i64) -> Vec<u8> {
        let mut weights = vec![0f32; 4 * 3 * 3 * 3];
        for o in 0..4 {
            for i in 0..3 {
                for k in 0..9 {
                    weights[((o * 3 + i) * 9) + k] = if o == 3 || o == i { 1.0 / 9.0 } else { 0.0 };
                }
            }
        }
        let wt = TensorProto {
            name: "w".into(),
            dims: vec![4, 3, 3, 3],
            data_type: tensor_proto::DataType::Float as i32,
            float_data: weights,
            ..Default::default()
        };
        model(GraphProto {
            name: "tiny_cnn".into(),
            node: vec![
                node(
                    "Conv",
                    &["image", "w"],
                    "c",
                    vec![
                        ints("strides", &[2, 2]),
                        ints("pads", &[1, 1, 1, 1]),
                        ints("kernel_shape", &[3, 3]),
                    ],
                ),
                node("Relu", &["c"], "features", vec![]),
            ],
            initializer: vec![wt],
            input: vec![value("image", &[1, 3, h, w])],
            output: vec![value("features", &[1, 4, (h + 1) / 2, (w + 1) / 2])],
            ..Default::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("prefview-onnx-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    #[test]
    fn lpips_network_from_a_file_measures_distance() {
        let p = tmp("lpips.onnx", &testnets::lpips_like(32, 24));
        let l = Lpips::load(&p, 32, 24).unwrap();
        let a: Vec<u8> = (0..32 * 24 * 3).map(|i| (i % 251) as u8).collect();
        let b: Vec<u8> = a.iter().map(|v| v.saturating_add(40)).collect();
        assert!(l.distance(&a, &a).unwrap().abs() < 1e-9);
        let d = l.distance(&a, &b).unwrap();
        assert!(d > 0.01, "{d}");
        assert!(l.distance(&a, &b[..10]).is_err());
    }

    #[test]
    fn cnn_backbone_from_a_file_gives_bounded_spatial_features() {
        let p = tmp("cnn.onnx", &testnets::tiny_cnn(32, 24));
        let f = OnnxFeatures::load(&p, 32, 24, 3, 4).unwrap();
        assert_eq!(f.shape(), [4, 3, 4]);
        // Red on the left half, blue on the right, at another resolution than the network's.
        let (w, h) = (64, 48);
        let img: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                if i % w < w / 2 {
                    [255u8, 0, 0]
                } else {
                    [0, 0, 255]
                }
            })
            .collect();
        let v = f.extract(&img, w, h);
        assert_eq!(v.len(), 48);
        assert!(v.iter().all(|x| (-1.0..=1.0).contains(x)));
        // Channel 0 (red) is high on the left, low on the right; channel 2 (blue) the reverse.
        assert!(v[0] > v[3] && v[2 * 12 + 3] > v[2 * 12]);
    }

    #[test]
    fn a_file_that_is_not_onnx_is_named_in_the_error() {
        let p = tmp("broken.onnx", b"not a network");
        let e = Lpips::load(&p, 8, 8).err().unwrap();
        assert!(format!("{e:#}").contains("broken.onnx"), "{e:#}");
    }
}
