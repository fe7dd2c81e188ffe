//! Candidate camera poses, in the camera's optical frame (z forward, x
//! right, y down): a survey shell on a spherical cap around the tile grid's
//! centre, and a close-up shell aimed in turn at every tile and every gap
//! between tiles. Held-out evaluation views look at the damage sites from
//! close by, drawn from each site's line-of-sight cone, and candidates keep
//! their distance from them. [`check_sightlines`] refuses a cell where a
//! site is seen by too few candidates.

use geometry::{look_at, orbit_eye};
use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::ViewpointSection;
use crate::motion::Robot;
use crate::scene::{ray, RoiKind, Scene, Site};
use protocol::{CameraIntrinsics, ControlError};

/// `count` camera poses spread over the cap: stratified in azimuth and
/// elevation (a jittered golden-angle spiral), distances drawn in range.
pub fn sample_cap(
    cfg: &ViewpointSection,
    target: Point3<f64>,
    count: u32,
    seed: u64,
) -> Vec<Isometry3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let golden = 0.5 * (3.0 - 5f64.sqrt());
    (0..count)
        .map(|i| {
            let u = (i as f64 + rng.random_range(0.2..0.8)) / count as f64;
            let v = (i as f64 * golden + rng.random_range(-0.05..0.05)).rem_euclid(1.0);
            let el = cfg.elevation_deg[0] + u * (cfg.elevation_deg[1] - cfg.elevation_deg[0]);
            let az = cfg.azimuth_deg[0] + v * (cfg.azimuth_deg[1] - cfg.azimuth_deg[0]);
            let d = rng.random_range(cfg.distance_m[0]..=cfg.distance_m[1]);
            look_at(orbit_eye(target, d, az, el), target)
        })
        .collect()
}

/// Why candidates were dropped.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct Rejections {
    /// No IK solution at all.
    pub unreachable: u32,
    /// Every IK branch leaves the joint limits or the workspace.
    pub out_of_limits: u32,
    /// Every branch collides, or no collision-free path from home exists.
    pub collision: u32,
    /// Within `evaluation_separation_deg` / `_m` of an evaluation view.
    pub near_evaluation: u32,
}

impl Rejections {
    /// All drops.
    pub fn total(&self) -> u32 {
        self.unreachable + self.out_of_limits + self.collision + self.near_evaluation
    }
    fn count(&mut self, e: &ControlError) {
        match e {
            ControlError::Unreachable { .. } => self.unreachable += 1,
            ControlError::OutOfLimits { .. } => self.out_of_limits += 1,
            _ => self.collision += 1,
        }
    }
}

/// A viewpoint that passed every check, with the joints that reach it.
#[derive(Debug, Clone)]
pub struct Reachable {
    /// Camera pose (achieved: FK of `joints`).
    pub world_from_camera: Isometry3<f64>,
    /// The IK branch chosen (nearest home).
    pub joints: Vec<f64>,
    /// For a per-site evaluation view: the kind of region it looks at.
    pub roi: Option<RoiKind>,
    /// For a per-site evaluation view: the point it looks at.
    pub looks_at: Option<Point3<f64>>,
}

/// The action set, the held-out evaluation set and the A×A path costs.
#[derive(Debug, Clone)]
pub struct ViewpointSet {
    /// Candidates, index = viewpoint id.
    pub candidates: Vec<Reachable>,
    /// Evaluation viewpoints (ids from `EVALUATION_ID_BASE`).
    pub evaluation: Vec<Reachable>,
    /// Row-major A×A end-effector path length of the planned move i → j, metres.
    pub path_cost_m: Vec<f64>,
    /// Candidates dropped and why.
    pub rejected: Rejections,
    /// The look-at target.
    pub target: Point3<f64>,
}

fn reach(robot: &Robot, id: u32, pose: &Isometry3<f64>) -> Result<Reachable, ControlError> {
    let joints = robot.solve(id, pose, &robot.home)?;
    robot.plan(&robot.home, &joints)?;
    Ok(Reachable {
        world_from_camera: robot.camera_pose(&joints),
        joints,
        roi: None,
        looks_at: None,
    })
}

/// `count` close-up poses, aimed in turn at the cell's aim points ([`Scene::aims`]:
/// tiles, gaps, grooves: its geometry, not its damage), each aim point's share
/// stratified in elevation and azimuth like [`sample_cap`]. Gaps and grooves
/// are looked into along their length, from either end (±30°).
pub fn sample_closeups(cfg: &ViewpointSection, scene: &Scene, seed: u64) -> Vec<Isometry3<f64>> {
    let aims = &scene.aims;
    if aims.is_empty() || cfg.closeup_count == 0 {
        return vec![];
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xc105_e0b5);
    let per = (cfg.closeup_count as usize).div_ceil(aims.len());
    let golden = 0.5 * (3.0 - 5f64.sqrt());
    let [e0, e1] = cfg.closeup_elevation_deg;
    let [a0, a1] = cfg.closeup_azimuth_deg;
    (0..cfg.closeup_count as usize)
        .map(|i| {
            let (k, q) = (i % aims.len(), i / aims.len());
            let aim = aims[k];
            let u = (q as f64 + rng.random_range(0.2..0.8)) / per as f64;
            let v = (q as f64 * golden + k as f64 * 0.37 + rng.random_range(-0.05..0.05))
                .rem_euclid(1.0);
            // orbit_eye's azimuth puts the eye at −(cos az, sin az) from the aim.
            let az_of = |h: Vector3<f64>| (-h.y).atan2(-h.x).to_degrees();
            let (az, el) = match (aim.along, aim.facing) {
                (Some(l), _) => {
                    let end = if q % 2 == 0 { -1.0 } else { 1.0 };
                    (az_of(l * end) + (v - 0.5) * 60.0, e0 + u * (e1 - e0))
                }
                // In front of a side face, below 60° so that the face is not grazed.
                (None, Some(n)) => (az_of(n) + (v - 0.5) * 100.0, e0 + u * (e1.min(60.0) - e0)),
                (None, None) => (a0 + v * (a1 - a0), e0 + u * (e1 - e0)),
            };
            let az = (az + 180.0).rem_euclid(360.0) - 180.0;
            let d = rng.random_range(cfg.closeup_distance_m[0]..=cfg.closeup_distance_m[1]);
            look_at(orbit_eye(aim.point, d, az, el), aim.point)
        })
        .collect()
}

/// Per-site close-up evaluation views: for each damage site in turn,
/// `per_roi` poses at `roi_evaluation_distance_m` along directions drawn from
/// the cone of `roi_evaluation_cone_deg` around its normal, with line of
/// sight to it and reachable. Fails naming a site that gets too few.
fn sample_site_views(
    robot: &Robot,
    scene: &Scene,
    cfg: &ViewpointSection,
) -> anyhow::Result<Vec<Reachable>> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5173_e7a1);
    let mut out = vec![];
    let floor = scene.table.height_m + 0.03;
    for site in scene.sites() {
        let mut got = 0;
        for _ in 0..600 {
            if got == cfg.evaluation_per_roi {
                break;
            }
            let dir = random_in_cone(&mut rng, &site.normal, cfg.roi_evaluation_cone_deg);
            let d = rng
                .random_range(cfg.roi_evaluation_distance_m[0]..=cfg.roi_evaluation_distance_m[1]);
            let eye = site.point + dir * d;
            if eye.z < floor || !ray::line_of_sight(scene, &site.point, &site.normal, &eye) {
                continue;
            }
            if let Ok(mut r) = reach(robot, u32::MAX, &look_at(eye, site.point)) {
                r.roi = Some(site.roi);
                r.looks_at = Some(site.point);
                out.push(r);
                got += 1;
            }
        }
        if got < cfg.evaluation_per_roi {
            anyhow::bail!(
                "only {got} of {} evaluation views of {} have line of sight and are reachable at {:?} m within {}° of its normal: widen viewpoints.roi_evaluation_distance_m or roi_evaluation_cone_deg, or move the site (another scene seed)",
                cfg.evaluation_per_roi,
                site.describe(scene),
                cfg.roi_evaluation_distance_m,
                cfg.roi_evaluation_cone_deg
            );
        }
    }
    Ok(out)
}

/// A direction drawn uniformly over the cone of `half_angle_deg` around `n`.
fn random_in_cone(rng: &mut ChaCha8Rng, n: &Vector3<f64>, half_angle_deg: f64) -> Vector3<f64> {
    let cos_max = half_angle_deg.to_radians().cos();
    let c = rng.random_range(cos_max..=1.0);
    let a = rng.random_range(0.0..std::f64::consts::TAU);
    let (u, v) = ray::perpendiculars(n);
    let s = (1.0 - c * c).max(0.0).sqrt();
    (n * c + u * (s * a.cos()) + v * (s * a.sin())).normalize()
}

/// Whether a camera at `eye` is within `min_deg` (seen from the evaluation
/// view's site) or `min_m` of evaluation view `e`.
pub fn near_evaluation(e: &Reachable, eye: &Point3<f64>, min_deg: f64, min_m: f64) -> bool {
    let e_eye = Point3::from(e.world_from_camera.translation.vector);
    if (e_eye - eye).norm() < min_m {
        return true;
    }
    let Some(site) = e.looks_at else {
        return false;
    };
    let (a, b) = (e_eye - site, eye - site);
    a.angle(&b).to_degrees() < min_deg
}

/// How a candidate sees a site: in the image with a margin, with line of
/// sight, at incidence ≤ `max_incidence_deg`, at `mm_per_px` or finer.
/// Returns the site's footprint (metres per pixel) when seen.
pub fn sees(
    scene: &Scene,
    k: &CameraIntrinsics,
    world_from_camera: &Isometry3<f64>,
    site_point: &Point3<f64>,
    normal: &Vector3<f64>,
    max_incidence_deg: f64,
) -> Option<f64> {
    let eye = Point3::from(world_from_camera.translation.vector);
    let c = world_from_camera.inverse() * site_point;
    if c.z <= 0.01 {
        return None;
    }
    let (u, v, _) = k.project(&c)?;
    let m = 2.0;
    if u < m || v < m || u > k.width as f64 - m || v > k.height as f64 - m {
        return None;
    }
    let to_eye = (eye - site_point).normalize();
    if to_eye.dot(normal) < max_incidence_deg.to_radians().cos() {
        return None;
    }
    if !ray::line_of_sight(scene, site_point, normal, &eye) {
        return None;
    }
    Some(c.z / k.fx)
}

/// Largest incidence at which the sightline guard counts a view, degrees.
pub const GUARD_INCIDENCE_DEG: f64 = 80.0;
/// Fewest pixels across a site's region, foreshortened, for the guard to count a view (a
/// site smaller than a pixel is not seen; small test cameras still pass).
pub const GUARD_PIXELS: f64 = 1.0;

/// The candidates that see `site` as the sightline guard counts them
/// (incidence ≤ [`GUARD_INCIDENCE_DEG`], at least [`GUARD_PIXELS`] across
/// its region, foreshortened).
pub fn sightlines(
    scene: &Scene,
    k: &CameraIntrinsics,
    candidates: &[Reachable],
    site: &Site,
) -> usize {
    candidates
        .iter()
        .filter(|c| {
            let eye = Point3::from(c.world_from_camera.translation.vector);
            let cos = (eye - site.point).normalize().dot(&site.normal);
            sees(
                scene,
                k,
                &c.world_from_camera,
                &site.point,
                &site.normal,
                GUARD_INCIDENCE_DEG,
            )
            .is_some_and(|m_per_px| 2.0 * site.roi_radius * cos / m_per_px >= GUARD_PIXELS)
        })
        .count()
}

/// Refuses a cell in which some damage site is seen by fewer than
/// `viewpoints.min_sightlines` candidates, naming the site.
pub fn check_sightlines(
    scene: &Scene,
    k: &CameraIntrinsics,
    set: &ViewpointSet,
    cfg: &ViewpointSection,
) -> anyhow::Result<()> {
    for site in scene.sites() {
        let n = sightlines(scene, k, &set.candidates, &site);
        if n < cfg.min_sightlines as usize {
            anyhow::bail!(
                "{} is seen with line of sight by {n} candidate viewpoint{} (at most {GUARD_INCIDENCE_DEG}° from its surface's normal, at least {GUARD_PIXELS} pixels across), fewer than viewpoints.min_sightlines = {}: no policy could reconstruct it; add close-up candidates (viewpoints.closeup_count), widen the viewpoint ranges, or move the site (another scene seed)",
                site.describe(scene),
                if n == 1 { "" } else { "s" },
                cfg.min_sightlines
            );
        }
    }
    Ok(())
}

impl ViewpointSet {
    /// Samples, checks and costs the viewpoints of `cfg` for `robot` in
    /// `scene`: the evaluation views first (from the sites' geometry, blind
    /// to the candidates), then the candidates that keep their distance from them.
    pub fn build(robot: &Robot, scene: &Scene, cfg: &ViewpointSection) -> anyhow::Result<Self> {
        let target = cfg.look_at.map(Point3::from).unwrap_or(scene.center);
        let evaluation = if cfg.evaluation_per_roi > 0 {
            sample_site_views(robot, scene, cfg)?
        } else {
            survey_evaluation(robot, scene, cfg)
        };
        let mut rejected = Rejections::default();
        let poses: Vec<Isometry3<f64>> = sample_cap(cfg, target, cfg.count, cfg.seed)
            .into_iter()
            .chain(sample_closeups(cfg, scene, cfg.seed))
            .collect();
        let candidates: Vec<Reachable> = poses
            .iter()
            .enumerate()
            .filter_map(|(i, pose)| {
                let eye = Point3::from(pose.translation.vector);
                if evaluation.iter().any(|e| {
                    near_evaluation(
                        e,
                        &eye,
                        cfg.evaluation_separation_deg,
                        cfg.evaluation_separation_m,
                    )
                }) {
                    rejected.near_evaluation += 1;
                    return None;
                }
                match reach(robot, i as u32, pose) {
                    Ok(r) => Some(r),
                    Err(e) => {
                        tracing::debug!(candidate = i, error = %e, "candidate dropped");
                        rejected.count(&e);
                        None
                    }
                }
            })
            .collect();
        let a = candidates.len();
        let path_cost_m: Vec<f64> = (0..a * a)
            .map(|k| {
                let (i, j) = (k / a, k % a);
                if i == j {
                    return 0.0;
                }
                robot
                    .plan(&candidates[i].joints, &candidates[j].joints)
                    .map(|p| p.path_length_m)
                    .unwrap_or(f64::INFINITY)
            })
            .collect();
        Ok(Self {
            candidates,
            evaluation,
            path_cost_m,
            rejected,
            target,
        })
    }
}

/// The survey-style evaluation: `evaluation_count` cameras looking at the
/// damage sites in turn from the cap's directions, closer than the cap.
fn survey_evaluation(robot: &Robot, scene: &Scene, cfg: &ViewpointSection) -> Vec<Reachable> {
    let sites = scene.damage_sites();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xe7a1_5eed);
    let mut evaluation = Vec::new();
    let mut tries = 0;
    while evaluation.len() < cfg.evaluation_count as usize && tries < 400 && !sites.is_empty() {
        let site = sites[tries % sites.len()];
        tries += 1;
        let d = rng.random_range(cfg.evaluation_distance_m[0]..=cfg.evaluation_distance_m[1]);
        let el = rng.random_range(cfg.elevation_deg[0].max(50.0)..=cfg.elevation_deg[1].max(55.0));
        let az = rng.random_range(cfg.azimuth_deg[0]..=cfg.azimuth_deg[1]);
        let pose = look_at(orbit_eye(site, d, az, el), site);
        if let Ok(r) = reach(robot, u32::MAX, &pose) {
            evaluation.push(r);
        }
    }
    evaluation
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::rig;
    use crate::scene::{SceneFile, Surface, Tile};

    /// A shipped scene's cell and viewpoint set, built once for the tests
    /// that read it (a restricted cell's set takes 20-30 s to build).
    fn cell(scene: &str) -> &'static (Config, Scene, ViewpointSet) {
        static GAPS: std::sync::OnceLock<(Config, Scene, ViewpointSet)> =
            std::sync::OnceLock::new();
        static BRICKS: std::sync::OnceLock<(Config, Scene, ViewpointSet)> =
            std::sync::OnceLock::new();
        let slot = match scene {
            "tiles-gaps-3x3" => &GAPS,
            "bricks-bored-2x3" => &BRICKS,
            other => panic!("no cached cell for {other}: add one"),
        };
        slot.get_or_init(|| build_cell(scene))
    }

    /// The demo's restricted cell: `scene` with both shells and per-site evaluation.
    fn build_cell(scene: &str) -> (Config, Scene, ViewpointSet) {
        let mut cfg = Config {
            scene: Some(scene.into()),
            ..Config::default()
        };
        cfg.camera.width = 320;
        cfg.camera.height = 240;
        cfg.viewpoints.count = 24;
        cfg.viewpoints.closeup_count = 110;
        cfg.viewpoints.evaluation_per_roi = 2;
        let scene = rig::scene(&cfg).unwrap();
        let robot = rig::robot(&cfg, &scene).unwrap();
        let set = ViewpointSet::build(&robot, &scene, &cfg.viewpoints).unwrap();
        (cfg, scene, set)
    }

    #[test]
    fn the_sightline_guard_refuses_a_site_nothing_sees() {
        let (cfg, scene, set) = cell("tiles-gaps-3x3");
        let k = rig::intrinsics(cfg);
        check_sightlines(scene, &k, set, &cfg.viewpoints).unwrap();
        // Wall the first site in: a box over it, 2 mm off its surface.
        let site = scene.sites()[0].clone();
        let mut walled = scene.clone();
        let n = site.normal;
        let rot = nalgebra::UnitQuaternion::rotation_between(&Vector3::z(), &n)
            .unwrap_or_else(nalgebra::UnitQuaternion::identity);
        walled.tiles.push(Tile::new(
            Isometry3::from_parts(
                nalgebra::Translation3::from((site.point + n * 0.004).coords),
                rot,
            ),
            Vector3::new(0.03, 0.03, 0.002),
            99,
        ));
        let e = check_sightlines(&walled, &k, set, &cfg.viewpoints)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&site.describe(scene)) && e.contains("by 0 candidate viewpoints"),
            "{e}"
        );
    }

    #[test]
    fn evaluation_views_keep_their_distance_from_every_candidate() {
        let (cfg, scene, set) = cell("bricks-bored-2x3");
        let v = &cfg.viewpoints;
        let sites = scene.sites();
        assert_eq!(
            set.evaluation.len(),
            sites.len() * v.evaluation_per_roi as usize
        );
        assert!(
            set.candidates.len() >= 60,
            "{} candidates",
            set.candidates.len()
        );
        for e in &set.evaluation {
            let eye = Point3::from(e.world_from_camera.translation.vector);
            let site = e.looks_at.unwrap();
            let d = (eye - site).norm();
            assert!(
                d >= v.roi_evaluation_distance_m[0] - 0.01
                    && d <= v.roi_evaluation_distance_m[1] + 0.01,
                "evaluation view {d:.3} m from its site"
            );
            for c in &set.candidates {
                let ce = Point3::from(c.world_from_camera.translation.vector);
                assert!((ce - eye).norm() >= v.evaluation_separation_m);
                let angle = (eye - site).angle(&(ce - site)).to_degrees();
                assert!(
                    angle >= v.evaluation_separation_deg,
                    "candidate {angle:.1}° from an evaluation view"
                );
            }
        }
        let kinds: std::collections::BTreeSet<_> = set.evaluation.iter().map(|e| e.roi).collect();
        assert!(kinds.contains(&Some(RoiKind::Bore)) && kinds.contains(&Some(RoiKind::Side)));
    }

    /// Whether the rim of `tile`'s bore leaves the segment from wall point
    /// `p` to `eye` free, in closed form in the tile's frame: the segment
    /// must reach the top face's plane inside the bore before it meets the
    /// wall again.
    fn rim_leaves_free(tile: &Tile, p: &Point3<f64>, eye: &Point3<f64>) -> bool {
        let b = tile.bore.unwrap();
        let (lp, le) = (tile.tile_from_world * p, tile.tile_from_world * eye);
        let d = le - lp;
        if d.z <= 0.0 {
            return false;
        }
        let s_top = (tile.half.z - lp.z) / d.z;
        let (cx, cy) = (lp.x - b.center.x, lp.y - b.center.y);
        let a = d.x * d.x + d.y * d.y;
        // The line leaves the circle again at s = -2 (p - c)·d / |d|² (p is on it).
        let s_wall = if a < 1e-18 {
            f64::INFINITY
        } else {
            -2.0 * (cx * d.x + cy * d.y) / a
        };
        s_wall > 0.0 && s_top <= s_wall && s_top <= 1.0
    }

    #[test]
    fn a_bore_wall_is_out_of_view_where_the_rim_blocks_the_line_of_sight() {
        // Against the closed form: points down one bore's wall, eyes all over
        // the cell, on a single untilted brick (nothing else to block).
        let mut f = SceneFile::parse(crate::scene::SHIPPED[4].1, "bricks-bored-2x3.toml").unwrap();
        (f.tiles.rows, f.tiles.cols, f.tiles.max_tilt_deg) = (1, 1, 0.0);
        f.damage.surfaces = vec![RoiKind::Top];
        let lone = f.build().unwrap();
        let tile = &lone.tiles[0];
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (mut free, mut blocked) = (0, 0);
        for _ in 0..4000 {
            let (mid, h) = tile.extent(Surface::BoreWall);
            let uv = mid
                + nalgebra::Vector2::new(
                    rng.random_range(-h.x..h.x),
                    rng.random_range(-h.y..h.y) * 0.98,
                );
            let lp = tile.point(Surface::BoreWall, uv);
            let (p, n) = (
                tile.world_from_tile * lp,
                tile.world_from_tile.rotation * tile.normal(Surface::BoreWall, &lp),
            );
            let eye = tile.world_from_tile.translation.vector
                + Vector3::new(
                    rng.random_range(-0.2..0.2),
                    rng.random_range(-0.2..0.2),
                    rng.random_range(0.03..0.3),
                );
            let eye = Point3::from(eye);
            let expect = rim_leaves_free(tile, &p, &eye) && (eye - p).dot(&n) > 0.0;
            assert_eq!(
                ray::line_of_sight(&lone, &p, &n, &eye),
                expect,
                "wall point {p}, eye {eye}"
            );
            if expect {
                free += 1
            } else {
                blocked += 1
            }
        }
        assert!(
            free > 200 && blocked > 200,
            "{free} free, {blocked} blocked"
        );
        // In the shipped cell: no candidate is counted as seeing a bore-wall
        // site that its bore's rim hides.
        let (cfg, scene, set) = cell("bricks-bored-2x3");
        let k = rig::intrinsics(cfg);
        let mut hidden = 0;
        for site in scene.sites().iter().filter(|s| s.roi == RoiKind::Bore) {
            for c in &set.candidates {
                let eye = Point3::from(c.world_from_camera.translation.vector);
                if !rim_leaves_free(&scene.tiles[site.tile], &site.point, &eye) {
                    hidden += 1;
                    assert!(sees(
                        scene,
                        &k,
                        &c.world_from_camera,
                        &site.point,
                        &site.normal,
                        89.0
                    )
                    .is_none());
                }
            }
        }
        assert!(hidden > 50, "only {hidden} hidden pairs");
    }

    #[test]
    fn cap_samples_respect_ranges_and_look_at_target() {
        let cfg = ViewpointSection::default();
        let target = Point3::new(0.3, 0.0, 0.02);
        for iso in sample_cap(&cfg, target, 64, 3) {
            let eye = Point3::from(iso.translation.vector);
            let d = (eye - target).norm();
            assert!(
                d >= cfg.distance_m[0] - 1e-9 && d <= cfg.distance_m[1] + 1e-9,
                "distance {d}"
            );
            let el = ((eye.z - target.z) / d).asin().to_degrees();
            assert!(
                el >= cfg.elevation_deg[0] - 1e-6 && el <= cfg.elevation_deg[1] + 1e-6,
                "elevation {el}"
            );
            let forward = iso.rotation * Vector3::z();
            assert!((forward - (target - eye).normalize()).norm() < 1e-9);
        }
    }
}
