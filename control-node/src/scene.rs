//! The reactor-tile scene: a table with a grid of slightly tilted graphite
//! tiles whose surface carries procedural texture and damage (cracks, pits,
//! erosion) — the regions of interest. Built from a TOML scene file with a seed.

use std::path::Path;

use anyhow::{bail, Context};
use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A scene file, as written in TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneFile {
    /// Shown in descriptions and reports.
    pub name: String,
    /// Seed of the tile layout and damage.
    pub seed: u64,
    #[serde(default)]
    pub table: TableSpec,
    #[serde(default)]
    pub tiles: TileSpec,
    #[serde(default)]
    pub damage: DamageSpec,
    #[serde(default)]
    pub light: LightSpec,
}

/// `[table]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TableSpec {
    /// Table top extent along x and y, metres.
    pub size_m: [f64; 2],
    /// Centre of the table top in base_link (x, y), metres.
    pub center_m: [f64; 2],
    /// Height of the table top, metres (the arm's base stands on it at 0).
    pub height_m: f64,
    /// Linear RGB albedo in [0, 1].
    pub color: [f64; 3],
}

impl Default for TableSpec {
    fn default() -> Self {
        Self {
            size_m: [1.0, 1.0],
            center_m: [0.25, 0.0],
            height_m: 0.0,
            color: [0.36, 0.37, 0.38],
        }
    }
}

/// `[tiles]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TileSpec {
    /// Grid rows (along x) and columns (along y).
    pub rows: u32,
    pub cols: u32,
    /// Tile top face extent (x, y), metres.
    pub size_m: [f64; 2],
    /// Tile thickness, metres.
    pub thickness_m: f64,
    /// Gap between neighbouring tiles, metres.
    pub gap_m: f64,
    /// Grid centre on the table (x, y) in base_link, metres.
    pub center_m: [f64; 2],
    /// Largest tilt of a tile about x or y, degrees (each tile draws its own).
    pub max_tilt_deg: f64,
    /// Largest turn of a tile about z, degrees.
    pub max_yaw_deg: f64,
    /// Linear RGB albedo of the graphite.
    pub color: [f64; 3],
}

impl Default for TileSpec {
    fn default() -> Self {
        Self {
            rows: 3,
            cols: 3,
            size_m: [0.06, 0.06],
            thickness_m: 0.02,
            gap_m: 0.008,
            center_m: [0.32, 0.0],
            max_tilt_deg: 5.0,
            max_yaw_deg: 4.0,
            color: [0.13, 0.13, 0.14],
        }
    }
}

/// Kinds of damage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DamageKind {
    /// A thin dark branching line.
    Crack,
    /// A small round cavity.
    Pit,
    /// A rough, lighter patch where material is gone.
    Erosion,
}

/// `[damage]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DamageSpec {
    /// How many damage sites.
    pub count: u32,
    /// Kinds to draw from, in turn.
    pub kinds: Vec<DamageKind>,
    /// Size range of a site (crack length, pit or erosion diameter), metres.
    pub size_m: [f64; 2],
    /// Tiles (row-major indices) that carry damage; empty = any tile.
    pub on_tiles: Vec<u32>,
}

impl Default for DamageSpec {
    fn default() -> Self {
        Self {
            count: 5,
            kinds: vec![DamageKind::Crack, DamageKind::Pit, DamageKind::Erosion],
            size_m: [0.008, 0.025],
            on_tiles: vec![],
        }
    }
}

/// `[light]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LightSpec {
    /// Direction the light travels (towards the scene), base_link.
    pub direction: [f64; 3],
    /// Ambient share of the illumination in [0, 1].
    pub ambient: f64,
}

impl Default for LightSpec {
    fn default() -> Self {
        Self {
            direction: [0.35, 0.25, -1.0],
            ambient: 0.3,
        }
    }
}

/// One damage site on a tile's top face, in tile coordinates (metres from the face centre).
#[derive(Debug, Clone, PartialEq)]
pub struct Damage {
    /// Which kind.
    pub kind: DamageKind,
    /// Centre on the face.
    pub center: Point2<f64>,
    /// Radius of the region of interest around it.
    pub roi_radius: f64,
    /// Crack polyline (cracks only).
    pub polyline: Vec<Point2<f64>>,
    /// Pit or erosion radius; crack half-width.
    pub radius: f64,
    /// Noise seed of the site.
    pub seed: u32,
}

/// A tile: a box with its top face at local z = +half.z.
#[derive(Debug, Clone, PartialEq)]
pub struct Tile {
    /// Pose of the box centre.
    pub world_from_tile: Isometry3<f64>,
    /// Half extents.
    pub half: Vector3<f64>,
    /// Damage on the top face.
    pub damage: Vec<Damage>,
}

/// The scene, ready to render and to collide with.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Name from the file.
    pub name: String,
    /// The table.
    pub table: TableSpec,
    /// The tiles.
    pub tiles: Vec<Tile>,
    /// Graphite albedo.
    pub tile_color: [f64; 3],
    /// Unit direction the light travels.
    pub light_dir: Vector3<f64>,
    /// Ambient share.
    pub ambient: f64,
    /// Centre of the tile grid on the table top (the default look-at target).
    pub center: Point3<f64>,
}

/// The three layouts shipped with the control node.
pub const SHIPPED: [(&str, &str); 3] = [
    ("tiles-3x3", include_str!("../assets/scenes/tiles-3x3.toml")),
    ("tiles-2x4", include_str!("../assets/scenes/tiles-2x4.toml")),
    (
        "tiles-4x4-sparse",
        include_str!("../assets/scenes/tiles-4x4-sparse.toml"),
    ),
];

impl SceneFile {
    /// Loads a scene file, naming the file and the field on errors.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read scene file {}", path.display()))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses scene TOML; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> anyhow::Result<Self> {
        let s: SceneFile = toml::from_str(text).map_err(|e| {
            anyhow::anyhow!("invalid scene file {origin}: {}", e.to_string().trim_end())
        })?;
        s.validate()
            .with_context(|| format!("invalid scene file {origin}"))?;
        Ok(s)
    }

    /// The default scene (`tiles-3x3`).
    pub fn default_scene() -> Self {
        Self::parse(SHIPPED[0].1, "tiles-3x3.toml").expect("shipped scene is valid")
    }

    fn validate(&self) -> anyhow::Result<()> {
        let t = &self.tiles;
        if t.rows == 0 || t.cols == 0 || t.rows * t.cols > 64 {
            bail!(
                "tiles.rows × tiles.cols must be between 1 and 64 (got {} × {})",
                t.rows,
                t.cols
            );
        }
        if !(t.size_m[0] > 0.005 && t.size_m[1] > 0.005 && t.thickness_m > 0.0 && t.gap_m >= 0.0) {
            bail!("tiles.size_m must exceed 5 mm, tiles.thickness_m be positive and tiles.gap_m non-negative");
        }
        if !(0.0..=20.0).contains(&t.max_tilt_deg) {
            bail!(
                "tiles.max_tilt_deg must be within [0, 20] (got {})",
                t.max_tilt_deg
            );
        }
        let d = &self.damage;
        if d.count > 0 && d.kinds.is_empty() {
            bail!("damage.kinds must name at least one kind when damage.count > 0");
        }
        if !(d.size_m[0] > 0.0
            && d.size_m[0] <= d.size_m[1]
            && d.size_m[1] < t.size_m[0].min(t.size_m[1]))
        {
            bail!(
                "damage.size_m must be [min, max] with 0 < min ≤ max < the tile size (got {:?})",
                d.size_m
            );
        }
        if let Some(bad) = d.on_tiles.iter().find(|&&i| i >= t.rows * t.cols) {
            bail!(
                "damage.on_tiles names tile {bad}, but there are only {} tiles",
                t.rows * t.cols
            );
        }
        if !(0.0..=1.0).contains(&self.light.ambient)
            || Vector3::from(self.light.direction).norm() < 1e-6
        {
            bail!("light.ambient must be within [0, 1] and light.direction non-zero");
        }
        if self.light.direction[2] >= 0.0 {
            bail!(
                "light.direction must point down (negative z), got {:?}",
                self.light.direction
            );
        }
        Ok(())
    }

    /// Lays out the tiles and damage from the seed.
    pub fn build(&self) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let t = &self.tiles;
        let pitch = [t.size_m[0] + t.gap_m, t.size_m[1] + t.gap_m];
        let half = Vector3::new(t.size_m[0] / 2.0, t.size_m[1] / 2.0, t.thickness_m / 2.0);
        let top = self.table.height_m;
        let mut tiles = Vec::new();
        for r in 0..t.rows {
            for c in 0..t.cols {
                let x = t.center_m[0] + (r as f64 - (t.rows as f64 - 1.0) / 2.0) * pitch[0];
                let y = t.center_m[1] + (c as f64 - (t.cols as f64 - 1.0) / 2.0) * pitch[1];
                let tilt = t.max_tilt_deg.to_radians();
                let (rx, ry) = (
                    rng.random_range(-tilt..=tilt),
                    rng.random_range(-tilt..=tilt),
                );
                let yaw = rng.random_range(-1.0..=1.0) * t.max_yaw_deg.to_radians();
                let rot = UnitQuaternion::from_euler_angles(rx, ry, yaw);
                // Rest the lowest corner on the table: lift by the tilted box's half height.
                let lift = (0..8)
                    .map(|k| {
                        let corner = Vector3::new(
                            if k & 1 == 0 { -half.x } else { half.x },
                            if k & 2 == 0 { -half.y } else { half.y },
                            if k & 4 == 0 { -half.z } else { half.z },
                        );
                        -(rot * corner).z
                    })
                    .fold(0.0, f64::max);
                tiles.push(Tile {
                    world_from_tile: Isometry3::from_parts(
                        Translation3::new(x, y, top + lift),
                        rot,
                    ),
                    half,
                    damage: vec![],
                });
            }
        }
        let d = &self.damage;
        let candidates: Vec<usize> = if d.on_tiles.is_empty() {
            (0..tiles.len()).collect()
        } else {
            d.on_tiles.iter().map(|&i| i as usize).collect()
        };
        for k in 0..d.count as usize {
            let kind = d.kinds[k % d.kinds.len()];
            let tile = candidates[rng.random_range(0..candidates.len())];
            let size = rng.random_range(d.size_m[0]..=d.size_m[1]);
            let h = tiles[tile].half;
            let margin = size / 2.0 + 0.003;
            let (mx, my) = ((h.x - margin).max(0.0), (h.y - margin).max(0.0));
            let center = Point2::new(rng.random_range(-mx..=mx), rng.random_range(-my..=my));
            let seed = rng.random();
            let damage = match kind {
                DamageKind::Crack => {
                    let mut pts = vec![center];
                    let mut dir = rng.random_range(0.0..std::f64::consts::TAU);
                    let steps = 6;
                    for _ in 0..steps {
                        dir += rng.random_range(-0.6..0.6);
                        let last = *pts.last().unwrap();
                        let next = last
                            + nalgebra::Vector2::new(dir.cos(), dir.sin()) * (size / steps as f64);
                        pts.push(Point2::new(
                            next.x.clamp(-h.x + 0.002, h.x - 0.002),
                            next.y.clamp(-h.y + 0.002, h.y - 0.002),
                        ));
                    }
                    let mid = pts[pts.len() / 2];
                    let roi = pts.iter().map(|p| (p - mid).norm()).fold(0.0, f64::max) + 0.004;
                    Damage {
                        kind,
                        center: mid,
                        roi_radius: roi,
                        polyline: pts,
                        radius: rng.random_range(0.0004..0.0008),
                        seed,
                    }
                }
                DamageKind::Pit => Damage {
                    kind,
                    center,
                    roi_radius: size / 2.0 + 0.003,
                    polyline: vec![],
                    radius: size / 2.0,
                    seed,
                },
                DamageKind::Erosion => Damage {
                    kind,
                    center,
                    roi_radius: size / 2.0 + 0.002,
                    polyline: vec![],
                    radius: size / 2.0,
                    seed,
                },
            };
            tiles[tile].damage.push(damage);
        }
        Scene {
            name: self.name.clone(),
            table: self.table.clone(),
            tiles,
            tile_color: t.color,
            light_dir: Vector3::from(self.light.direction).normalize(),
            ambient: self.light.ambient,
            center: Point3::new(t.center_m[0], t.center_m[1], top + t.thickness_m),
        }
    }
}

impl Scene {
    /// World positions of every damage site (centres on the tile faces).
    pub fn damage_sites(&self) -> Vec<Point3<f64>> {
        self.tiles
            .iter()
            .flat_map(|t| {
                t.damage
                    .iter()
                    .map(move |d| t.world_from_tile * Point3::new(d.center.x, d.center.y, t.half.z))
            })
            .collect()
    }

    /// Highest point of any tile above the table, metres.
    pub fn top_z(&self) -> f64 {
        self.tiles
            .iter()
            .map(|t| t.world_from_tile.translation.z + t.half.norm())
            .fold(self.table.height_m, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_scenes_parse_and_differ() {
        let scenes: Vec<Scene> = SHIPPED
            .iter()
            .map(|(n, t)| SceneFile::parse(t, n).unwrap().build())
            .collect();
        let counts: Vec<usize> = scenes.iter().map(|s| s.tiles.len()).collect();
        assert_eq!(counts, [9, 8, 16]);
        for s in &scenes {
            assert!(!s.damage_sites().is_empty(), "{} has no damage", s.name);
        }
    }

    #[test]
    fn same_seed_same_scene() {
        let f = SceneFile::default_scene();
        assert_eq!(f.build().tiles, f.build().tiles);
        let mut g = f.clone();
        g.seed += 1;
        assert_ne!(f.build().tiles, g.build().tiles);
    }

    #[test]
    fn tiles_rest_on_the_table_without_sinking_into_it() {
        for (n, t) in SHIPPED {
            let s = SceneFile::parse(t, n).unwrap().build();
            for tile in &s.tiles {
                let lowest = (0..8)
                    .map(|k| {
                        let h = tile.half;
                        let c = Point3::new(
                            if k & 1 == 0 { -h.x } else { h.x },
                            if k & 2 == 0 { -h.y } else { h.y },
                            if k & 4 == 0 { -h.z } else { h.z },
                        );
                        (tile.world_from_tile * c).z
                    })
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    (lowest - s.table.height_m).abs() < 1e-9,
                    "{n}: lowest corner at {lowest}"
                );
            }
        }
    }

    #[test]
    fn bad_scene_names_field_and_file() {
        let e = SceneFile::parse("name = 'x'\nseed = 1\n[tiles]\nrowz = 3\n", "lab.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("lab.toml") && e.contains("rowz"), "{e}");
        let e = format!(
            "{:#}",
            SceneFile::parse(
                "name = 'x'\nseed = 1\n[damage]\non_tiles = [99]\n",
                "lab.toml"
            )
            .unwrap_err()
        );
        assert!(
            e.contains("lab.toml") && e.contains("damage.on_tiles"),
            "{e}"
        );
    }
}
