//! Small networks on candle (CPU): the MLPs of the reward model and the policy.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{linear, Linear, VarBuilder};

/// A multilayer perceptron with tanh hidden layers.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// `dims` = [input, hidden..., output]; parameters named `{prefix}.l{i}`.
    pub fn new(dims: &[usize], vb: VarBuilder) -> Result<Self> {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, d)| linear(d[0], d[1], vb.pp(format!("l{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let mut x = xs.clone();
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x)?;
            if i + 1 < n {
                x = x.tanh()?;
            }
        }
        Ok(x)
    }
}

/// A [rows, cols] f32 tensor from row vectors.
pub fn matrix(rows: &[Vec<f32>], device: &Device) -> Result<Tensor> {
    let cols = rows.first().map(|r| r.len()).unwrap_or(0);
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    Tensor::from_vec(flat, (rows.len(), cols), device)
}

/// The CPU device and dtype every network here uses.
pub fn cpu() -> (Device, DType) {
    (Device::Cpu, DType::F32)
}
