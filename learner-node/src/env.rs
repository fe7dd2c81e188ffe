//! The replay environment, in Gymnasium's shape: `reset(seed) -> (obs, info)`,
//! `step(a) -> (obs, reward, terminated, truncated, info)`, with the action
//! mask beside it. Observations come from the cached captures — each
//! viewpoint was captured once by the arm; nothing is re-rendered here.

use anyhow::Context;
use nalgebra::{Point3, Vector3};
use protocol::Description;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::cache::CaptureCache;
use crate::features::FeatureExtractor;
use crate::reward::{LabelledPair, RewardInputs};
use crate::roi::cells::RoiCells;
use crate::store::{Preference, Segment};

/// A capture "sees the ROI" when at least this share of its pixels are in the mask.
pub const ROI_SEEN: f32 = 0.002;

/// Geometric values r̂ sees of each step (after the features with `RewardInputs::Features`).
pub const GEOMETRY_INPUTS: usize = 10;

/// The ROI cells' values r̂ sees of each step with `RewardInputs::Cells`.
pub const CELL_INPUTS: usize = 2;

/// What the environment knows about the candidate viewpoints.
#[derive(Debug, Clone)]
pub struct EnvData {
    /// Features of the cached capture of each candidate.
    pub features: Vec<Vec<f32>>,
    /// Unit viewing direction of each candidate (base_link).
    pub directions: Vec<[f32; 3]>,
    /// Camera position relative to the look-at target, scaled to about ±1.
    pub positions: Vec<[f32; 3]>,
    /// Row-major A×A end-effector path length of the planned move i → j, metres.
    pub path_cost_m: Vec<f64>,
    /// Share of each candidate's capture inside the ROI mask (0 without a mask).
    pub roi_fraction: Vec<f32>,
    /// What r̂ sees of each step.
    pub inputs: RewardInputs,
    /// The ROI's cells each candidate resolves (none: no step resolves any).
    pub roi_cells: Option<RoiCells>,
}

impl EnvData {
    /// From the capture of every candidate: features through `fx`, camera
    /// direction and position (relative to the look-at target, /0.3 m), the
    /// ROI share of each capture's mask.
    pub fn from_captures(
        d: &Description,
        cache: &CaptureCache,
        fx: &dyn FeatureExtractor,
        inputs: RewardInputs,
    ) -> anyhow::Result<Self> {
        let target = crate::recon::look_at_target(d);
        let mut data = EnvData {
            features: vec![],
            directions: vec![],
            positions: vec![],
            path_cost_m: d.path_cost_m.clone(),
            roi_fraction: vec![],
            inputs,
            roi_cells: None,
        };
        for v in &d.candidates {
            let c = cache.get(v.id).with_context(|| {
                format!(
                    "viewpoint {} has no capture; every candidate is captured before learning",
                    v.id
                )
            })?;
            data.features
                .push(fx.extract(&c.rgb, c.width as usize, c.height as usize));
            let pose = v
                .world_from_camera
                .to_isometry()
                .map_err(anyhow::Error::msg)
                .with_context(|| format!("viewpoint {} has an invalid pose", v.id))?;
            let dir = pose.rotation * Vector3::z();
            data.directions
                .push([dir.x as f32, dir.y as f32, dir.z as f32]);
            let p = Point3::from(pose.translation.vector) - target;
            data.positions
                .push([(p.x / 0.3) as f32, (p.y / 0.3) as f32, (p.z / 0.3) as f32]);
            // Inside the ROI as the metrics count it: a non-zero mask pixel.
            data.roi_fraction.push(c.mask.as_ref().map_or(0.0, |m| {
                m.iter().filter(|&&x| x != 0).count() as f32 / m.len().max(1) as f32
            }));
        }
        Ok(data)
    }

    /// Number of candidates A.
    pub fn actions(&self) -> usize {
        self.features.len()
    }

    /// Path length of the move i → j, metres.
    pub fn cost(&self, i: usize, j: usize) -> f64 {
        self.path_cost_m[i * self.actions() + j]
    }

    /// Width of [`EnvData::reward_input`].
    pub fn reward_input_dim(&self) -> usize {
        match self.inputs {
            RewardInputs::Geometry => GEOMETRY_INPUTS,
            RewardInputs::Cells => GEOMETRY_INPUTS + CELL_INPUTS,
            RewardInputs::Features => self.features[0].len() + GEOMETRY_INPUTS,
        }
    }

    /// Smallest angle between `a`'s viewing direction and those of `among`, /π (1 when empty).
    fn novelty(&self, among: impl Iterator<Item = usize>, a: usize) -> f32 {
        let d = self.directions[a];
        among
            .map(|v| {
                let e = self.directions[v];
                (d[0] * e[0] + d[1] * e[1] + d[2] * e[2])
                    .clamp(-1.0, 1.0)
                    .acos()
                    / std::f32::consts::PI
            })
            .fold(1.0f32, f32::min)
    }

    /// r̂'s input for taking viewpoint `a` after having visited `visited` in a
    /// segment of `k`: (the capture's features,) where the camera is and
    /// looks, how new its view direction is (smallest angle to a visited one,
    /// /π), how much of the ROI the capture shows (√share), how new its
    /// direction is among the visited views that see the ROI (0 when it sees
    /// none), with `RewardInputs::Cells` how much of the ROI's cells it
    /// resolves and how many of them no visited view resolved (√share each,
    /// [`RoiCells`]), and how far into the segment.
    pub fn reward_input(&self, visited: &[usize], a: usize, k: usize) -> Vec<f32> {
        let mut x = match self.inputs {
            RewardInputs::Features => self.features[a].clone(),
            RewardInputs::Geometry | RewardInputs::Cells => {
                Vec::with_capacity(GEOMETRY_INPUTS + CELL_INPUTS)
            }
        };
        x.extend_from_slice(&self.directions[a]);
        x.extend_from_slice(&self.positions[a]);
        x.push(self.novelty(visited.iter().copied(), a) * 4.0 - 1.0);
        let roi = self.roi_fraction[a];
        x.push(roi.sqrt() * 2.0 - 1.0);
        let roi_novelty = if roi >= ROI_SEEN {
            self.novelty(
                visited
                    .iter()
                    .copied()
                    .filter(|&v| self.roi_fraction[v] >= ROI_SEEN),
                a,
            )
        } else {
            0.0
        };
        x.push(roi_novelty * 4.0 - 1.0);
        if self.inputs == RewardInputs::Cells {
            let (share, new) = self
                .roi_cells
                .as_ref()
                .map_or((0.0, 0.0), |c| (c.share(a), c.new_share(visited, a)));
            x.push(share.sqrt() * 2.0 - 1.0);
            x.push(new.sqrt() * 2.0 - 1.0);
        }
        x.push(visited.len() as f32 / k as f32 * 2.0 - 1.0);
        x
    }

    /// r̂ inputs of every step of a stored segment, its viewpoint ids mapped to candidates of `d`.
    pub fn inputs_of(&self, d: &Description, s: &Segment) -> anyhow::Result<Vec<Vec<f32>>> {
        let idx = s
            .viewpoints
            .iter()
            .map(|v| {
                d.candidates
                    .iter()
                    .position(|c| c.id == *v)
                    .with_context(|| {
                        format!(
                            "segment {} visits viewpoint {v}, which is not a candidate",
                            s.id
                        )
                    })
            })
            .collect::<anyhow::Result<Vec<usize>>>()?;
        Ok(self.segment_inputs(&idx))
    }

    /// The operator's answers as labelled pairs of r̂ inputs.
    pub fn labelled(
        &self,
        d: &Description,
        segments: &[Segment],
        answers: &[Preference],
    ) -> anyhow::Result<Vec<LabelledPair>> {
        let inputs = |id: i64| -> anyhow::Result<Vec<Vec<f32>>> {
            let s = segments.iter().find(|s| s.id == id).with_context(|| {
                format!("an answer names segment {id}, which the store does not hold")
            })?;
            self.inputs_of(d, s)
        };
        answers
            .iter()
            .map(|p| {
                Ok(LabelledPair {
                    a: inputs(p.segment_a)?,
                    b: inputs(p.segment_b)?,
                    mu: p.mu as f32,
                })
            })
            .collect()
    }

    /// r̂ inputs of every step of a segment (its first viewpoint included).
    pub fn segment_inputs(&self, segment: &[usize]) -> Vec<Vec<f32>> {
        (0..segment.len())
            .map(|t| self.reward_input(&segment[..t], segment[t], segment.len()))
            .collect()
    }
}

/// Extra information of a step or reset.
#[derive(Debug, Clone, PartialEq)]
pub struct Info {
    /// Valid next actions: unvisited and reachable from here.
    pub action_mask: Vec<bool>,
    /// Path length of the move just made, metres (0 after reset).
    pub path_length_m: f64,
    /// Viewpoints visited so far, in order.
    pub visited: Vec<usize>,
}

/// The result of `step`.
#[derive(Debug, Clone)]
pub struct StepResult {
    pub observation: Vec<f32>,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    pub info: Info,
}

/// Maps an r̂ input to a reward.
pub type RewardFn<'a> = Box<dyn FnMut(&[f32]) -> f32 + 'a>;

/// Episodes of `k` captures over the cached viewpoints, rewarded by a reward function.
pub struct ReplayEnv<'a> {
    data: &'a EnvData,
    k: usize,
    motion_cost: f64,
    reward: RewardFn<'a>,
    visited: Vec<usize>,
    rng: ChaCha8Rng,
}

impl<'a> ReplayEnv<'a> {
    /// `reward` maps an r̂ input to a reward; `motion_cost` is λ in r = r̂ − λ·path_length.
    pub fn new(data: &'a EnvData, k: usize, motion_cost: f64, reward: RewardFn<'a>) -> Self {
        assert!(
            k >= 2 && k <= data.actions(),
            "episode length {k} needs 2..={} viewpoints",
            data.actions()
        );
        Self {
            data,
            k,
            motion_cost,
            reward,
            visited: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(0),
        }
    }

    /// Observation width: features + visited mask + steps left.
    pub fn observation_dim(&self) -> usize {
        self.data.features[0].len() + self.data.actions() + 1
    }

    /// Number of actions A.
    pub fn actions(&self) -> usize {
        self.data.actions()
    }

    fn observation(&self) -> Vec<f32> {
        let cur = *self.visited.last().expect("reset first");
        let mut o = self.data.features[cur].clone();
        o.extend(
            (0..self.data.actions()).map(|i| if self.visited.contains(&i) { 1.0 } else { -1.0 }),
        );
        o.push((self.k - self.visited.len()) as f32 / self.k as f32 * 2.0 - 1.0);
        o
    }

    /// Unvisited viewpoints reachable from the current one.
    pub fn action_mask(&self) -> Vec<bool> {
        let cur = *self.visited.last().expect("reset first");
        (0..self.data.actions())
            .map(|a| !self.visited.contains(&a) && self.data.cost(cur, a).is_finite())
            .collect()
    }

    fn info(&self, path_length_m: f64) -> Info {
        Info {
            action_mask: self.action_mask(),
            path_length_m,
            visited: self.visited.clone(),
        }
    }

    /// Starts an episode at a random viewpoint (or `start`), re-seeding when `seed` is given.
    pub fn reset_at(&mut self, seed: Option<u64>, start: Option<usize>) -> (Vec<f32>, Info) {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        let start = start.unwrap_or_else(|| self.rng.random_range(0..self.data.actions()));
        self.visited = vec![start];
        (self.observation(), self.info(0.0))
    }

    /// Gymnasium `reset(seed)`.
    pub fn reset(&mut self, seed: Option<u64>) -> (Vec<f32>, Info) {
        self.reset_at(seed, None)
    }

    /// Gymnasium `step(action)`; a masked action is an error, not a silent no-op.
    pub fn step(&mut self, action: usize) -> anyhow::Result<StepResult> {
        let mask = self.action_mask();
        anyhow::ensure!(
            action < mask.len() && mask[action],
            "action {action} is not allowed here (visited or unreachable)"
        );
        let cur = *self.visited.last().unwrap();
        let x = self.data.reward_input(&self.visited, action, self.k);
        let path = self.data.cost(cur, action);
        let reward = (self.reward)(&x) - (self.motion_cost * path) as f32;
        self.visited.push(action);
        let terminated = self.visited.len() == self.k;
        let mut info = self.info(path);
        if terminated {
            info.action_mask = vec![false; self.data.actions()];
        }
        Ok(StepResult {
            observation: self.observation(),
            reward,
            terminated,
            truncated: false,
            info,
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn toy(a: usize) -> EnvData {
        EnvData {
            features: (0..a).map(|i| vec![i as f32 / a as f32; 4]).collect(),
            directions: (0..a)
                .map(|i| {
                    let t = i as f32 * 0.3;
                    [t.cos(), t.sin(), 0.0]
                })
                .collect(),
            positions: vec![[0.0; 3]; a],
            path_cost_m: (0..a * a)
                .map(|k| ((k / a) as f64 - (k % a) as f64).abs() * 0.1)
                .collect(),
            roi_fraction: (0..a).map(|i| if i % 2 == 0 { 0.1 } else { 0.0 }).collect(),
            inputs: RewardInputs::Features,
            roi_cells: None,
        }
    }

    #[test]
    fn episode_of_k_captures_with_mask_and_motion_cost() {
        let data = toy(6);
        let mut env = ReplayEnv::new(&data, 3, 1.0, Box::new(|_| 0.5));
        let (obs, info) = env.reset_at(Some(1), Some(2));
        assert_eq!(obs.len(), env.observation_dim());
        assert!(!info.action_mask[2] && info.action_mask.iter().filter(|m| **m).count() == 5);
        let s = env.step(4).unwrap();
        assert!((s.reward - (0.5 - 0.2)).abs() < 1e-6, "{}", s.reward);
        assert!(!s.terminated && (s.info.path_length_m - 0.2).abs() < 1e-12);
        assert!(env.step(4).is_err(), "a visited viewpoint was allowed");
        let s = env.step(0).unwrap();
        assert!(s.terminated && !s.truncated);
        assert_eq!(s.info.visited, vec![2, 4, 0]);
    }

    #[test]
    fn novelty_falls_for_repeated_directions() {
        let data = toy(6);
        let fresh = data.reward_input(&[], 1, 4);
        let near = data.reward_input(&[2], 1, 4);
        let n = data.features[0].len() + 6;
        assert!(fresh[n] > near[n]);
    }

    #[test]
    fn roi_novelty_counts_only_views_that_see_the_roi() {
        let mut data = toy(6);
        data.inputs = RewardInputs::Geometry;
        assert_eq!(data.reward_input(&[], 0, 4).len(), data.reward_input_dim());
        // Viewpoint 2 sees the ROI; 1 and 3 (its neighbours in direction) do not.
        let alone = data.reward_input(&[1, 3], 2, 4);
        let beside = data.reward_input(&[0, 1], 2, 4);
        let (roi, novelty) = (7, 8);
        assert!(alone[roi] > -1.0, "{alone:?}");
        assert_eq!(
            alone[novelty], 3.0,
            "no visited view sees the ROI: {alone:?}"
        );
        assert!(beside[novelty] < alone[novelty], "{beside:?}");
        // A view without ROI gets the floor value, however new it is.
        assert_eq!(data.reward_input(&[], 1, 4)[novelty], -1.0);
    }

    #[test]
    fn roi_cell_inputs_count_what_a_step_newly_resolves() {
        let mut data = toy(3);
        data.inputs = RewardInputs::Cells;
        let (share, new) = (9, 10);
        assert_eq!(data.reward_input(&[], 0, 3)[share], -1.0, "no cells: floor");
        data.roi_cells = Some(RoiCells {
            centres: vec![[0.0; 3]; 4],
            normals: vec![[0.0; 3]; 4],
            resolved: vec![vec![0, 1, 2, 3], vec![0, 1], vec![]],
        });
        let first = data.reward_input(&[], 1, 3);
        assert_eq!(
            (first[share], first[new]),
            (0.5f32.sqrt() * 2.0 - 1.0, first[share])
        );
        // After a view that resolves all of them, nothing is new.
        let after = data.reward_input(&[0], 1, 3);
        assert_eq!((after[share], after[new]), (first[share], -1.0));
        assert_eq!(after.len(), data.reward_input_dim());
    }
}
