//! Small networks on candle (CPU): the MLPs of the reward model and the policy.
//!
//! Their weights are drawn from a seeded stream here, not by candle: candle's
//! CPU generator is the thread's OS-seeded `rand::rng()` and refuses
//! `Device::set_seed`, so `candle_nn::linear` gave every run other weights.

use candle_core::{DType, Device, Module, Result, Tensor, Var};
use candle_nn::{Linear, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A multilayer perceptron with tanh hidden layers.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// `dims` = [input, hidden..., output]; parameters `{prefix}.l{i}.weight` and
    /// `.bias` in `varmap`, drawn from `rng` with candle's `linear` init:
    /// Kaiming-normal weights (fan-in, ReLU gain) and biases uniform in ±1/√fan-in.
    pub fn new(
        dims: &[usize],
        varmap: &VarMap,
        prefix: &str,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let (dev, dt) = cpu();
        let mut vars = varmap
            .data()
            .lock()
            .expect("the varmap lock is never poisoned");
        let mut var = |name: String, shape: &[usize], draw: &mut dyn FnMut() -> f32| {
            if vars.contains_key(&name) {
                candle_core::bail!("parameter {name} is already in the varmap");
            }
            let values: Vec<f32> = (0..shape.iter().product()).map(|_| draw()).collect();
            let v = Var::from_tensor(&Tensor::from_vec(values, shape, &dev)?.to_dtype(dt)?)?;
            let t = v.as_tensor().clone();
            vars.insert(name, v);
            Ok(t)
        };
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, d)| {
                let (fan_in, out) = (d[0], d[1]);
                let std = (2.0 / fan_in as f64).sqrt();
                let bound = 1.0 / (fan_in as f64).sqrt();
                let w = var(format!("{prefix}.l{i}.weight"), &[out, fan_in], &mut || {
                    (std * standard_normal(rng)) as f32
                })?;
                let b = var(format!("{prefix}.l{i}.bias"), &[out], &mut || {
                    rng.random_range(-bound..bound) as f32
                })?;
                Ok(Linear::new(w, Some(b)))
            })
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }
}

/// The variables whose names start with `prefix`, in name order (the
/// varmap is a hash map: its own order changes from run to run).
pub fn vars_named(varmap: &VarMap, prefix: &str) -> Vec<Var> {
    let vars = varmap
        .data()
        .lock()
        .expect("the varmap lock is never poisoned");
    let mut named: Vec<(&String, &Var)> =
        vars.iter().filter(|(k, _)| k.starts_with(prefix)).collect();
    named.sort_by(|a, b| a.0.cmp(b.0));
    named.into_iter().map(|(_, v)| v.clone()).collect()
}

/// One draw of N(0, 1) (Box–Muller; the second value is dropped).
fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    // 1 − u lies in (0, 1], so the logarithm is finite.
    let u: f64 = 1.0 - rng.random::<f64>();
    let v: f64 = rng.random();
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

/// The stream a network's initial weights are drawn from for `seed`: stream 1,
/// so it never repeats the numbers the same seed gives a trainer (stream 0).
pub fn init_rng(seed: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(1);
    rng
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

#[cfg(test)]
mod tests {
    use super::*;

    fn weights(seed: u64) -> Vec<f32> {
        let varmap = VarMap::new();
        Mlp::new(&[200, 100, 1], &varmap, "m", &mut init_rng(seed)).unwrap();
        vars_named(&varmap, "m.l0.weight")[0]
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn initial_weights_follow_the_seed_with_kaiming_scale() {
        let w = weights(4);
        assert_eq!(w, weights(4), "the same seed gave other weights");
        assert_ne!(w, weights(5), "another seed gave the same weights");
        let n = w.len() as f64;
        let mean = w.iter().map(|&x| x as f64).sum::<f64>() / n;
        let std = (w.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
        // N(0, 2 / fan-in): std 0.1 for 200 inputs; 20,000 draws.
        assert!(
            mean.abs() < 0.003 && (std - 0.1).abs() < 0.003,
            "{mean} {std}"
        );
    }

    #[test]
    fn a_parameter_name_is_never_taken_twice() {
        let varmap = VarMap::new();
        let mut rng = init_rng(0);
        Mlp::new(&[3, 2], &varmap, "m", &mut rng).unwrap();
        let e = Mlp::new(&[3, 2], &varmap, "m", &mut rng).unwrap_err();
        assert!(e.to_string().contains("m.l0.weight"), "{e}");
    }
}
