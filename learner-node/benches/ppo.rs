//! `cargo bench -p learner-node --bench ppo`: how fast the replay environment
//! steps, alone and rewarded by a reward model, and how many environment
//! steps a second PPO trains on (rollouts and updates together), on the
//! demo's shape: 48 candidates, 480 observation features, 10 steps an episode.
//! Prints one JSON line per measurement; the ratios say what limits PPO.

use std::time::Instant;

use learner_node::env::{EnvData, ReplayEnv};
use learner_node::ppo::{Policy, PpoConfig};
use learner_node::reward::{LabelledPair, RewardConfig, RewardModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const A: usize = 48;
const FEATURES: usize = 480;
const K: usize = 10;

fn data(rng: &mut ChaCha8Rng) -> EnvData {
    EnvData {
        features: (0..A)
            .map(|_| (0..FEATURES).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect(),
        directions: (0..A)
            .map(|i| {
                let t = i as f32 * 0.13;
                [t.cos() * 0.6, t.sin() * 0.6, -0.8]
            })
            .collect(),
        positions: (0..A)
            .map(|_| {
                [
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    1.0,
                ]
            })
            .collect(),
        path_cost_m: (0..A * A).map(|_| rng.random_range(0.05..0.6)).collect(),
        roi_fraction: (0..A)
            .map(|i| if i % 3 == 0 { 0.05 } else { 0.0 })
            .collect(),
        inputs: Default::default(),
        roi_cells: None,
    }
}

fn steps_per_s(env: &mut ReplayEnv<'_>, steps: usize, rng: &mut ChaCha8Rng) -> f64 {
    let (_, mut info) = env.reset(Some(1));
    let t = Instant::now();
    for _ in 0..steps {
        let valid: Vec<usize> = (0..A).filter(|&a| info.action_mask[a]).collect();
        let s = env
            .step(valid[rng.random_range(0..valid.len())])
            .expect("a valid action");
        info = if s.terminated {
            env.reset(None).1
        } else {
            s.info
        };
    }
    steps as f64 / t.elapsed().as_secs_f64()
}

fn main() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let d = data(&mut rng);
    let bare = steps_per_s(
        &mut ReplayEnv::new(&d, K, 2.0, Box::new(|_| 0.0)),
        20_000,
        &mut rng,
    );
    println!(r#"{{"measure":"env steps/s, constant reward","value":{bare:.0}}}"#);

    // A reward model trained on a few pairs of random segments, as in a session.
    let pairs: Vec<LabelledPair> = (0..48)
        .map(|i| {
            let seg = |rng: &mut ChaCha8Rng| {
                let mut ids: Vec<usize> = (0..A).collect();
                for j in (1..A).rev() {
                    ids.swap(j, rng.random_range(0..=j));
                }
                d.segment_inputs(&ids[..K])
            };
            LabelledPair {
                a: seg(&mut rng),
                b: seg(&mut rng),
                mu: (i % 2) as f32,
            }
        })
        .collect();
    let mut reward = RewardModel::new(d.reward_input_dim(), &RewardConfig::default(), 1).unwrap();
    let t = Instant::now();
    reward.train(&pairs, 1).unwrap();
    let train_s = t.elapsed().as_secs_f64();
    println!(
        r#"{{"measure":"reward model training on 48 answers with 5-fold cross-validation, s","value":{train_s:.2}}}"#
    );
    let r = &reward;
    let rewarded = steps_per_s(
        &mut ReplayEnv::new(
            &d,
            K,
            2.0,
            Box::new(move |x: &[f32]| r.reward(&[x.to_vec()]).map(|v| v[0]).unwrap_or(0.0)),
        ),
        5_000,
        &mut rng,
    );
    println!(r#"{{"measure":"env steps/s, reward model","value":{rewarded:.0}}}"#);

    let cfg = PpoConfig {
        learning_rate: 1e-3,
        updates_per_round: 6,
        ..Default::default()
    };
    let mut policy = Policy::new(FEATURES + A + 1, A, cfg.hidden, 1).unwrap();
    let mut env = ReplayEnv::new(
        &d,
        K,
        2.0,
        Box::new(move |x: &[f32]| r.reward(&[x.to_vec()]).map(|v| v[0]).unwrap_or(0.0)),
    );
    let t = Instant::now();
    policy.train(&mut env, &cfg, 1).unwrap();
    let ppo = (cfg.n_steps * cfg.updates_per_round) as f64 / t.elapsed().as_secs_f64();
    println!(
        r#"{{"measure":"PPO env steps/s (rollouts and updates, Table I batch and n-steps)","value":{ppo:.0}}}"#
    );
    println!(
        r#"{{"measure":"share of PPO time in the environment","value":{:.3}}}"#,
        ppo / rewarded
    );
}
