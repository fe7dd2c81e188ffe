//! The rasteriser's fast path: the same splats, tiles and compositing as
//! [`raster`] (its scalar code stays as the reference the tests hold this
//! to), rearranged for a CPU:
//!
//! - **binning by one depth sort**: the visible splats are sorted once by
//!   depth (then index), and a counting scatter writes each into its tiles'
//!   lists in that order, so every list is depth-ordered without a sort of
//!   (tile, depth) keys; the lists equal [`raster::bin`]'s;
//! - **SIMD compositing**: a tile's 256 pixels go through the kernel
//!   `lanes` at a time (8 with AVX2 + FMA, 16 with AVX-512 where built, 4
//!   with NEON; picked at run time by `pulp`), forward and backward, with a
//!   polynomial `exp`;
//! - **row culling**: a splat is skipped for a row of lanes its alpha cannot
//!   reach 1/255 on (an exact bound from the conic and the opacity, so the
//!   image is the reference's);
//! - **frames in tile order**: each tile's pixels are contiguous, so tiles
//!   are written in parallel without a merge, and the buffers, the packed
//!   lists and the per-tile gradients are reused from step to step.
//!
//! Determinism: each tile's gradients are summed over its lanes in lane
//! order and the tiles' sums are merged in tile order, so the result does
//! not depend on the number of threads.

use pulp::{Arch, Simd, WithSimd};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::raster::{Bins, Camera, Splat, SplatGrad, ALPHA_MAX, ALPHA_MIN, TILE, T_MIN};

/// Pixels of a tile.
pub const TILE_PX: usize = TILE * TILE;

/// The fast path's levers (config `[recon.gaussians.raster]`), each measured
/// on and off by `scripts/recon-levers`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct RasterLevers {
    /// Composite with the CPU's SIMD lanes (false: one pixel at a time
    /// through the same kernel).
    pub simd: bool,
    /// Bin by one depth sort and a counting scatter (false: one comparison
    /// sort of (tile, depth, index) keys, as the reference does).
    pub depth_sort: bool,
    /// Skip a splat for the rows of lanes its alpha cannot reach.
    pub row_cull: bool,
    /// Keep each Gaussian's projection for the backward pass (false: project again).
    pub keep_projection: bool,
    /// Run today's reference rasteriser ([`raster`]) instead of this one.
    pub reference: bool,
}

impl Default for RasterLevers {
    fn default() -> Self {
        Self {
            simd: true,
            depth_sort: true,
            row_cull: true,
            keep_projection: true,
            reference: false,
        }
    }
}

/// One tile of a frame: its pixels row-major inside the tile.
#[derive(Clone)]
pub struct TilePx {
    pub rgb: [[f32; TILE_PX]; 3],
    /// Expected camera-z depth (not normalised by opacity).
    pub depth: [f32; TILE_PX],
    /// Final transmittance.
    pub trans: [f32; TILE_PX],
    /// How far into the tile's list each pixel went.
    pub last: [u32; TILE_PX],
}

impl Default for TilePx {
    fn default() -> Self {
        Self {
            rgb: [[0.0; TILE_PX]; 3],
            depth: [0.0; TILE_PX],
            trans: [1.0; TILE_PX],
            last: [0; TILE_PX],
        }
    }
}

/// Per-pixel planes in tile order (the loss's gradient, targets, weights).
pub type TilePlanes = [[f32; TILE_PX]; 3];

/// A frame in tile order; pixels beyond the image (edge tiles) are padding.
pub struct TiledFrame {
    pub width: usize,
    pub height: usize,
    pub tiles_x: usize,
    pub tiles: Vec<TilePx>,
    /// Each tile's lane groups' entries, from the forward pass, for the backward one.
    cells: Vec<Cells>,
}

impl TiledFrame {
    pub fn new(cam: &Camera) -> Self {
        let (tx, ty) = (cam.width.div_ceil(TILE), cam.height.div_ceil(TILE));
        Self {
            width: cam.width,
            height: cam.height,
            tiles_x: tx,
            tiles: vec![TilePx::default(); tx * ty],
            cells: (0..tx * ty).map(|_| Cells::default()).collect(),
        }
    }

    /// Tile and in-tile index of image pixel (x, y).
    pub fn locate(&self, x: usize, y: usize) -> (usize, usize) {
        (
            (y / TILE) * self.tiles_x + x / TILE,
            (y % TILE) * TILE + x % TILE,
        )
    }

    /// Row-major copies: colour, depth, transmittance.
    pub fn to_rows(&self) -> (Vec<[f32; 3]>, Vec<f32>, Vec<f32>) {
        let n = self.width * self.height;
        let (mut rgb, mut depth, mut trans) = (vec![[0.0; 3]; n], vec![0.0; n], vec![1.0; n]);
        for y in 0..self.height {
            for x in 0..self.width {
                let (t, p) = self.locate(x, y);
                let tile = &self.tiles[t];
                let i = y * self.width + x;
                rgb[i] = [tile.rgb[0][p], tile.rgb[1][p], tile.rgb[2][p]];
                depth[i] = tile.depth[p];
                trans[i] = tile.trans[p];
            }
        }
        (rgb, depth, trans)
    }
}

/// Row-major per-pixel values into tile order (0 beyond the image).
pub fn to_tiles(cam: &Camera, rows: &[[f32; 3]]) -> Vec<TilePlanes> {
    let frame = TiledFrame::new(cam);
    let mut out = vec![[[0.0; TILE_PX]; 3]; frame.tiles.len()];
    for y in 0..cam.height {
        for x in 0..cam.width {
            let (t, p) = frame.locate(x, y);
            for c in 0..3 {
                out[t][c][p] = rows[y * cam.width + x][c];
            }
        }
    }
    out
}

/// A splat as the kernels read it: contiguous, with the power below which
/// its alpha is under 1/255 and the half extents (pixels) of the ellipse
/// where it is not.
#[derive(Clone, Copy, Default)]
struct Packed {
    xy: [f32; 2],
    conic: [f32; 3],
    opacity: f32,
    min_power: f32,
    color: [f32; 3],
    depth: f32,
    /// Half extents in x and y of { power ≥ min_power }, slightly widened.
    ext: [f32; 2],
}

fn pack(s: &Splat) -> Packed {
    let min_power = super::raster::min_power(s.opacity);
    // power = −½ dᵀ Q d ≥ min_power ⇔ dᵀ Q d ≤ 2·L, L = −min_power; over
    // that ellipse |dx| ≤ √(2L Σxx), |dy| ≤ √(2L Σyy), Σ = Q⁻¹.
    let [a, b, c] = s.conic;
    let det = a * c - b * b;
    let l = -min_power;
    let ext = if l > 0.0 && det > 0.0 {
        [c / det, a / det].map(|v| (2.0 * l * v).max(0.0).sqrt() * 1.001 + 0.01)
    } else if l > 0.0 {
        [f32::INFINITY; 2]
    } else {
        [-1.0; 2]
    };
    Packed {
        xy: s.xy,
        conic: s.conic,
        opacity: s.opacity,
        min_power,
        color: s.color,
        depth: s.depth,
        ext,
    }
}

fn pack_list(splats: &[Splat], list: &[u32], out: &mut Vec<Packed>) {
    out.clear();
    out.extend(list.iter().map(|&i| pack(&splats[i as usize])));
}

/// Bins the splats into tiles, nearest first: [`raster::bin`]'s lists, by
/// one depth sort and a counting scatter (or, with `depth_sort` off, by its
/// sort of keys). Reuses `bins`' buffers.
pub fn bin_into(
    splats: &[Splat],
    cam: &Camera,
    depth_sort: bool,
    scratch: &mut BinScratch,
    bins: &mut Bins,
) {
    if !depth_sort {
        *bins = super::raster::bin(splats, cam);
        return;
    }
    let (tx, ty) = (cam.width.div_ceil(TILE), cam.height.div_ceil(TILE));
    let keys = &mut scratch.keys;
    keys.clear();
    // Depth is positive, so its bits order as the float does; the index breaks ties.
    keys.extend(
        splats
            .iter()
            .enumerate()
            .filter(|(_, s)| s.radius > 0.0)
            .map(|(i, s)| ((s.depth.to_bits() as u64) << 32) | i as u64),
    );
    keys.par_sort_unstable();
    bins.ranges.clear();
    bins.ranges.resize(tx * ty + 1, 0);
    for &k in keys.iter() {
        let r = splats[(k & 0xffff_ffff) as usize].rect;
        for y in r[1]..r[3] {
            for x in r[0]..r[2] {
                bins.ranges[(y as usize) * tx + x as usize + 1] += 1;
            }
        }
    }
    for t in 0..tx * ty {
        bins.ranges[t + 1] += bins.ranges[t];
    }
    let cursor = &mut scratch.cursor;
    cursor.clear();
    cursor.extend_from_slice(&bins.ranges[..tx * ty]);
    bins.order.clear();
    bins.order.resize(bins.ranges[tx * ty], 0);
    for &k in keys.iter() {
        let i = (k & 0xffff_ffff) as u32;
        let r = splats[i as usize].rect;
        for y in r[1]..r[3] {
            for x in r[0]..r[2] {
                let t = (y as usize) * tx + x as usize;
                bins.order[cursor[t]] = i;
                cursor[t] += 1;
            }
        }
    }
}

/// Buffers of the depth-sorted binning, kept between steps.
#[derive(Default)]
pub struct BinScratch {
    keys: Vec<u64>,
    cursor: Vec<usize>,
}

/// Floating-point operations a Gaussian–pixel pair costs, counted in the
/// kernels' source (an FMA is two): forward, the power 8, `exp_neg` 17, alpha
/// and transmittance 4, the weight 1, colour and depth 8 (38); backward, the
/// power 8, `exp_neg` 17, alpha and the transmittance's division 4, the
/// three channels' accumulated colour and alpha gradient 25, and the
/// gradients of opacity, position and conic 29 (83). Compares, masks and
/// selects are not counted.
pub const FORWARD_FLOPS_PER_PAIR: f64 = 38.0;
pub const BACKWARD_FLOPS_PER_PAIR: f64 = 83.0;

/// The SIMD lanes the compositing kernels get on this CPU.
pub fn simd_lanes() -> usize {
    struct Lanes;
    impl WithSimd for Lanes {
        type Output = usize;
        fn with_simd<S: Simd>(self, _: S) -> usize {
            S::F32_LANES
        }
    }
    Arch::new().dispatch(Lanes)
}

const IOTA: [f32; 16] = [
    0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0,
];

/// e^x for x ≤ 0 (the Gaussians' falloff), to about 2e-7 relative: 2^(x·log₂e)
/// split into an integer and a fraction in [−½, ½], the fraction's power by
/// its degree-6 Taylor polynomial.
#[inline(always)]
fn exp_neg<S: Simd>(s: S, x: S::f32s) -> S::f32s {
    // Clamped to [−87, 0]: lanes outside a splat's reach stay finite (their
    // contributions are masked off, and 0 · ∞ would not be).
    let x = s.min_f32s(s.max_f32s(x, s.splat_f32s(-87.0)), s.splat_f32s(0.0));
    let t = s.mul_f32s(x, s.splat_f32s(std::f32::consts::LOG2_E));
    // Round to nearest by the 1.5·2²³ trick; the integer sits in the low bits.
    let magic = s.splat_f32s(12_582_912.0);
    let shifted = s.add_f32s(t, magic);
    let n = s.sub_f32s(shifted, magic);
    let f = s.sub_f32s(t, n);
    let ni = s.sub_u32s(
        s.transmute_u32s_f32s(shifted),
        s.splat_u32s(12_582_912f32.to_bits()),
    );
    let c = [
        1.540_353e-4,
        1.333_355_8e-3,
        9.618_129e-3,
        5.550_411e-2,
        2.402_265e-1,
        6.931_472e-1,
        1.0,
    ];
    let mut p = s.splat_f32s(c[0]);
    for &k in &c[1..] {
        p = s.mul_add_e_f32s(p, f, s.splat_f32s(k));
    }
    // × 2ⁿ: add n to the exponent field.
    let scale = s.wrapping_dyn_shl_u32s(s.add_u32s(ni, s.splat_u32s(127)), s.splat_u32s(23));
    s.mul_f32s(p, s.transmute_f32s_u32s(scale))
}

/// `m ? a : b` lane by lane. pulp's own `select_f32s` is a default trait
/// method that is not always inlined, and then calls the blend as a function
/// (measured: 10 % of a bench run's samples); its `select_u32s` is inlined.
#[inline(always)]
fn sel<S: Simd>(s: S, m: S::m32s, a: S::f32s, b: S::f32s) -> S::f32s {
    s.transmute_f32s_u32s(s.select_u32s(m, s.transmute_u32s_f32s(a), s.transmute_u32s_f32s(b)))
}

/// Is any lane of `m` set? (An OR over the lanes: pulp's `reduce_max_f32s`
/// minds NaNs and showed in the profile; a float sum of the lanes measured
/// slower than this.)
#[inline(always)]
fn any<S: Simd>(s: S, m: S::m32s) -> bool {
    let u = s.select_u32s(m, s.splat_u32s(u32::MAX), s.splat_u32s(0));
    let mut or = 0u32;
    for &x in pulp::bytemuck::cast_slice::<S::u32s, u32>(std::slice::from_ref(&u)) {
        or |= x;
    }
    or != 0
}

/// The sum of a vector's lanes, in lane order.
#[inline(always)]
fn lane_sum<S: Simd>(v: &S::f32s) -> f32 {
    let lanes = pulp::bytemuck::cast_slice::<S::f32s, f32>(std::slice::from_ref(v));
    let mut sum = 0.0;
    for &x in lanes {
        sum += x;
    }
    sum
}

/// Each lane group's entries of a tile's list, ascending (CSR): the splats
/// whose reach (the box around { alpha ≥ 1/255 }) meets the group's pixel
/// centres; every entry in every group with culling off.
#[derive(Default)]
struct Cells {
    starts: Vec<u32>,
    idx: Vec<u32>,
    cursor: Vec<u32>,
    reach: Vec<[u8; 4]>,
}

impl Cells {
    fn build(&mut self, list: &[Packed], origin: [f32; 2], n: usize, cull: bool) {
        let (gpr, groups) = (TILE / n, TILE_PX / n);
        let m = list.len();
        self.starts.clear();
        self.starts.resize(groups + 1, 0);
        self.idx.clear();
        if !cull {
            for g in 0..groups {
                self.starts[g + 1] = ((g + 1) * m) as u32;
                self.idx.extend(0..m as u32);
            }
            return;
        }
        let last_row = TILE as i32 - 1;
        // The baseline x86-64 target has no rounding instruction: f32::ceil
        // and floor are libm calls there (measured: 3 % of a fit). These take
        // values in [−1, 16] (NaN, from an infinite reach, fails every test after).
        #[inline(always)]
        fn ceil(v: f32) -> i32 {
            let i = v as i32;
            i + i32::from((i as f32) < v)
        }
        #[inline(always)]
        fn floor(v: f32) -> i32 {
            let i = v as i32;
            i - i32::from((i as f32) > v)
        }
        let nf = n as f32;
        // Each entry's rows and groups, [r0, r1, c0, c1] (r0 > r1: none), once.
        self.reach.clear();
        self.reach.extend(list.iter().map(|p| {
            let y0 = p.xy[1] - p.ext[1] - origin[1] - 0.5;
            let y1 = p.xy[1] + p.ext[1] - origin[1] - 0.5;
            let x0 = (p.xy[0] - p.ext[0] - origin[0] - nf + 0.5) / nf;
            let x1 = (p.xy[0] + p.ext[0] - origin[0] - 0.5) / nf;
            let (r0, r1) = (
                ceil(y0.max(-1.0)).max(0),
                floor(y1.min(TILE as f32)).min(last_row),
            );
            let (c0, c1) = (
                ceil(x0.max(-1.0)).max(0),
                floor(x1.min(TILE as f32)).min(gpr as i32 - 1),
            );
            if r0 <= r1 && c0 <= c1 {
                [r0 as u8, r1 as u8, c0 as u8, c1 as u8]
            } else {
                [1, 0, 0, 0]
            }
        }));
        for &[r0, r1, c0, c1] in &self.reach {
            for r in r0 as usize..=r1 as usize {
                for c in c0 as usize..=c1 as usize {
                    self.starts[r * gpr + c + 1] += 1;
                }
            }
        }
        for g in 0..groups {
            self.starts[g + 1] += self.starts[g];
        }
        self.idx.resize(self.starts[groups] as usize, 0);
        self.cursor.clear();
        self.cursor.extend_from_slice(&self.starts[..groups]);
        for (k, &[r0, r1, c0, c1]) in self.reach.iter().enumerate() {
            for r in r0 as usize..=r1 as usize {
                for c in c0 as usize..=c1 as usize {
                    let g = r * gpr + c;
                    self.idx[self.cursor[g] as usize] = k as u32;
                    self.cursor[g] += 1;
                }
            }
        }
    }

    fn group(&self, g: usize) -> &[u32] {
        &self.idx[self.starts[g] as usize..self.starts[g + 1] as usize]
    }
}

/// The power of a splat at the lanes, computed as the reference does (so the
/// cut-offs fall on the same pixels).
#[inline(always)]
fn power<S: Simd>(s: S, p: &Packed, px: S::f32s, py: f32) -> (S::f32s, S::f32s, f32) {
    let dx = s.sub_f32s(s.splat_f32s(p.xy[0]), px);
    let dy = p.xy[1] - py;
    let c0dxdx = s.mul_f32s(s.mul_f32s(s.splat_f32s(p.conic[0]), dx), dx);
    let c2dydy = s.splat_f32s(p.conic[2] * dy * dy);
    let c1dxdy = s.mul_f32s(s.mul_f32s(s.splat_f32s(p.conic[1]), dx), s.splat_f32s(dy));
    let pw = s.sub_f32s(
        s.mul_f32s(s.splat_f32s(-0.5), s.add_f32s(c0dxdx, c2dydy)),
        c1dxdy,
    );
    (pw, dx, dy)
}

struct ForwardTile<'a> {
    list: &'a [Packed],
    origin: [f32; 2],
    background: [f32; 3],
    cull: bool,
    cells: &'a mut Cells,
    out: &'a mut TilePx,
}

impl WithSimd for ForwardTile<'_> {
    type Output = u64;

    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) -> u64 {
        let n = S::F32_LANES;
        assert!(
            n <= TILE && TILE.is_multiple_of(n),
            "{n} lanes do not divide a tile row"
        );
        let iota = s.partial_load_f32s(&IOTA[..n]);
        let (zero, one) = (s.splat_f32s(0.0), s.splat_f32s(1.0));
        let mut pairs = 0u64;
        self.cells.build(self.list, self.origin, n, self.cull);
        for g in 0..TILE_PX / n {
            let p0 = g * n;
            let (gx, gy) = (
                self.origin[0] + (p0 % TILE) as f32,
                self.origin[1] + (p0 / TILE) as f32,
            );
            let px = s.add_f32s(iota, s.splat_f32s(gx + 0.5));
            let py = gy + 0.5;
            let mut tr = one;
            let mut c = [zero; 3];
            let mut d = zero;
            let mut last = s.splat_u32s(0);
            let mut live = s.equal_f32s(one, one);
            let cell = self.cells.group(g);
            pairs += (cell.len() * n) as u64;
            for &k in cell {
                let p = &self.list[k as usize];
                let (pw, ..) = power(s, p, px, py);
                // No early-out on lanes that all miss: the branch mispredicts
                // more than the work it skips costs (measured).
                let mut ok = s.and_m32s(
                    live,
                    s.and_m32s(
                        s.less_than_or_equal_f32s(pw, zero),
                        s.greater_than_or_equal_f32s(pw, s.splat_f32s(p.min_power)),
                    ),
                );
                // Lanes below the cut-off are masked off; clamping them just
                // under it keeps o·e^power out of the denormals (slow on x86;
                // no difference measured on the bench's scene).
                let gv = exp_neg(s, s.max_f32s(pw, s.splat_f32s(p.min_power - 1.0)));
                let alpha = s.min_f32s(
                    s.mul_f32s(s.splat_f32s(p.opacity), gv),
                    s.splat_f32s(ALPHA_MAX),
                );
                ok = s.and_m32s(
                    ok,
                    s.greater_than_or_equal_f32s(alpha, s.splat_f32s(ALPHA_MIN)),
                );
                let next = s.mul_f32s(tr, s.sub_f32s(one, alpha));
                let ends = s.and_m32s(ok, s.less_than_f32s(next, s.splat_f32s(T_MIN)));
                live = s.and_m32s(live, s.not_m32s(ends));
                ok = s.and_m32s(ok, s.not_m32s(ends));
                let w = sel(s, ok, s.mul_f32s(alpha, tr), zero);
                for (ch, cv) in c.iter_mut().enumerate() {
                    *cv = s.mul_add_e_f32s(w, s.splat_f32s(p.color[ch]), *cv);
                }
                d = s.mul_add_e_f32s(w, s.splat_f32s(p.depth), d);
                tr = sel(s, ok, next, tr);
                last = s.select_u32s(ok, s.splat_u32s(k + 1), last);
                if !any(s, live) {
                    break;
                }
            }
            let out = &mut *self.out;
            for ch in 0..3 {
                let v = s.mul_add_e_f32s(tr, s.splat_f32s(self.background[ch]), c[ch]);
                s.partial_store_f32s(&mut out.rgb[ch][p0..p0 + n], v);
            }
            s.partial_store_f32s(&mut out.depth[p0..p0 + n], d);
            s.partial_store_f32s(&mut out.trans[p0..p0 + n], tr);
            s.partial_store_u32s(&mut out.last[p0..p0 + n], last);
        }
        pairs
    }
}

/// Per-thread buffers of the compositing kernels, kept between steps.
#[derive(Default)]
pub struct Scratch {
    packed: Vec<Packed>,
    acc: Vec<f32>,
    touched: Vec<bool>,
}

/// Composites the binned splats front to back over `background` into
/// `frame`; only the tiles `active` marks (the others are left clear).
/// Returns the Gaussian–pixel pairs evaluated.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    splats: &[Splat],
    bins: &Bins,
    background: [f32; 3],
    active: Option<&[bool]>,
    levers: &RasterLevers,
    frame: &mut TiledFrame,
) -> u64 {
    let tx = frame.tiles_x;
    let arch = Arch::new();
    frame
        .tiles
        .par_iter_mut()
        .zip(frame.cells.par_iter_mut())
        .enumerate()
        .map_init(Scratch::default, |scratch, (t, (out, cells))| {
            if active.is_some_and(|a| !a[t]) {
                *out = TilePx::default();
                cells.starts.clear();
                return 0;
            }
            pack_list(
                splats,
                &bins.order[bins.ranges[t]..bins.ranges[t + 1]],
                &mut scratch.packed,
            );
            let op = ForwardTile {
                list: &scratch.packed,
                origin: [((t % tx) * TILE) as f32, ((t / tx) * TILE) as f32],
                background,
                cull: levers.row_cull,
                cells,
                out,
            };
            if levers.simd {
                arch.dispatch(op)
            } else {
                op.with_simd(pulp::Scalar)
            }
        })
        .sum()
}

/// Gradient slots a list entry accumulates, each `lanes` wide: xy (2),
/// conic (3), opacity, colour (3).
const SLOTS: usize = 9;

struct BackwardTile<'a> {
    list: &'a [Packed],
    origin: [f32; 2],
    background: [f32; 3],
    cells: &'a Cells,
    px: &'a TilePx,
    dl: &'a TilePlanes,
    acc: &'a mut Vec<f32>,
    touched: &'a mut Vec<bool>,
    out: &'a mut [SplatGrad],
}

impl WithSimd for BackwardTile<'_> {
    type Output = u64;

    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) -> u64 {
        let n = S::F32_LANES;
        let m = self.list.len();
        // Grown, never cleared: an entry's slots are zeroed when it is first touched.
        if self.acc.len() < m * SLOTS * n {
            self.acc.resize(m * SLOTS * n, 0.0);
        }
        self.touched.clear();
        self.touched.resize(m, false);
        let touched = &mut self.touched[..];
        let (acc, _) = S::as_mut_simd_f32s(&mut self.acc[..m * SLOTS * n]);
        let iota = s.partial_load_f32s(&IOTA[..n]);
        let (zero, one) = (s.splat_f32s(0.0), s.splat_f32s(1.0));
        let mut pairs = 0u64;
        if self.cells.starts.len() != TILE_PX / n + 1 {
            // Not composited this step (an inactive tile): nothing to learn from.
            self.out.fill(SplatGrad::default());
            return 0;
        }
        for g in 0..TILE_PX / n {
            let p0 = g * n;
            let dl = [0, 1, 2].map(|c| s.partial_load_f32s(&self.dl[c][p0..p0 + n]));
            let mut zero_dl = true;
            for c in 0..3 {
                for &v in &self.dl[c][p0..p0 + n] {
                    zero_dl &= v == 0.0;
                }
            }
            let lasts = &self.px.last[p0..p0 + n];
            let mut kmax = 0;
            for &l in lasts {
                kmax = kmax.max(l as usize);
            }
            if zero_dl || kmax == 0 {
                continue;
            }
            let last = s.partial_load_u32s(lasts);
            let (gx, gy) = (
                self.origin[0] + (p0 % TILE) as f32,
                self.origin[1] + (p0 / TILE) as f32,
            );
            let px = s.add_f32s(iota, s.splat_f32s(gx + 0.5));
            let py = gy + 0.5;
            let t_final = s.partial_load_f32s(&self.px.trans[p0..p0 + n]);
            let mut tr = t_final;
            let bg_dot = s.mul_add_e_f32s(
                s.splat_f32s(self.background[2]),
                dl[2],
                s.mul_add_e_f32s(
                    s.splat_f32s(self.background[1]),
                    dl[1],
                    s.mul_f32s(s.splat_f32s(self.background[0]), dl[0]),
                ),
            );
            let mut accum = [zero; 3];
            let mut last_alpha = zero;
            let mut last_color = [zero; 3];
            let cell = self.cells.group(g);
            let end = cell.partition_point(|&k| (k as usize) < kmax);
            pairs += (end * n) as u64;
            for &k in cell[..end].iter().rev() {
                let k = k as usize;
                let p = &self.list[k];
                let (pw, dx, dy) = power(s, p, px, py);
                let mut ok = s.and_m32s(
                    s.less_than_u32s(s.splat_u32s(k as u32), last),
                    s.and_m32s(
                        s.less_than_or_equal_f32s(pw, zero),
                        s.greater_than_or_equal_f32s(pw, s.splat_f32s(p.min_power)),
                    ),
                );
                if !any(s, ok) {
                    continue;
                }
                // Lanes below the cut-off are masked off; clamping them just
                // under it keeps o·e^power out of the denormals (slow on x86;
                // no difference measured on the bench's scene).
                let gv = exp_neg(s, s.max_f32s(pw, s.splat_f32s(p.min_power - 1.0)));
                let og = s.mul_f32s(s.splat_f32s(p.opacity), gv);
                let alpha = s.min_f32s(og, s.splat_f32s(ALPHA_MAX));
                ok = s.and_m32s(
                    ok,
                    s.greater_than_or_equal_f32s(alpha, s.splat_f32s(ALPHA_MIN)),
                );
                if !any(s, ok) {
                    continue;
                }
                let one_minus = s.sub_f32s(one, alpha);
                tr = sel(s, ok, s.div_f32s(tr, one_minus), tr);
                let w = sel(s, ok, s.mul_f32s(alpha, tr), zero);
                let slot = &mut acc[k * SLOTS..(k + 1) * SLOTS];
                if !touched[k] {
                    touched[k] = true;
                    slot.fill(zero);
                }
                let mut dl_dalpha = zero;
                let la1 = s.sub_f32s(one, last_alpha);
                for ch in 0..3 {
                    let col = s.splat_f32s(p.color[ch]);
                    let a =
                        s.mul_add_e_f32s(last_alpha, last_color[ch], s.mul_f32s(la1, accum[ch]));
                    accum[ch] = sel(s, ok, a, accum[ch]);
                    dl_dalpha = s.mul_add_e_f32s(s.sub_f32s(col, accum[ch]), dl[ch], dl_dalpha);
                    slot[6 + ch] = s.mul_add_e_f32s(w, dl[ch], slot[6 + ch]);
                    last_color[ch] = sel(s, ok, col, last_color[ch]);
                }
                last_alpha = sel(s, ok, alpha, last_alpha);
                dl_dalpha = s.sub_f32s(
                    s.mul_f32s(dl_dalpha, tr),
                    s.mul_f32s(s.div_f32s(t_final, one_minus), bg_dot),
                );
                // Capped alpha: no gradient through it.
                let through = s.and_m32s(ok, s.less_than_f32s(og, s.splat_f32s(ALPHA_MAX)));
                let dl_dalpha = sel(s, through, dl_dalpha, zero);
                slot[5] = s.mul_add_e_f32s(gv, dl_dalpha, slot[5]);
                let dl_dg = s.mul_f32s(s.splat_f32s(p.opacity), dl_dalpha);
                let (gdx, gdy) = (s.mul_f32s(gv, dx), s.mul_f32s(gv, s.splat_f32s(dy)));
                let (c0, c1, c2) = (
                    s.splat_f32s(p.conic[0]),
                    s.splat_f32s(p.conic[1]),
                    s.splat_f32s(p.conic[2]),
                );
                let gx_ = s.add_f32s(s.mul_f32s(gdx, c0), s.mul_f32s(gdy, c1));
                let gy_ = s.add_f32s(s.mul_f32s(gdy, c2), s.mul_f32s(gdx, c1));
                slot[0] = s.sub_f32s(slot[0], s.mul_f32s(dl_dg, gx_));
                slot[1] = s.sub_f32s(slot[1], s.mul_f32s(dl_dg, gy_));
                let half = s.mul_f32s(s.splat_f32s(-0.5), dl_dg);
                slot[2] = s.mul_add_e_f32s(s.mul_f32s(gdx, dx), half, slot[2]);
                slot[3] = s.sub_f32s(
                    slot[3],
                    s.mul_f32s(s.mul_f32s(gdx, s.splat_f32s(dy)), dl_dg),
                );
                slot[4] = s.mul_add_e_f32s(s.mul_f32s(gdy, s.splat_f32s(dy)), half, slot[4]);
            }
        }
        // Each entry's lanes, summed in lane order.
        for (k, out) in self.out.iter_mut().enumerate() {
            if !touched[k] {
                *out = SplatGrad::default();
                continue;
            }
            let slot = &acc[k * SLOTS..(k + 1) * SLOTS];
            let sum = |v: S::f32s| lane_sum::<S>(&v);
            *out = SplatGrad {
                xy: [sum(slot[0]), sum(slot[1])],
                conic: [sum(slot[2]), sum(slot[3]), sum(slot[4])],
                opacity: sum(slot[5]),
                color: [sum(slot[6]), sum(slot[7]), sum(slot[8])],
            };
        }
        pairs
    }
}

/// Backward of [`forward`]: from d(loss)/d(pixel colour), in tile order, to
/// each splat's screen-space gradient (into `out`, one per splat; `entries`
/// is the per-entry buffer kept between steps).
#[allow(clippy::too_many_arguments)]
pub fn backward(
    splats: &[Splat],
    bins: &Bins,
    frame: &TiledFrame,
    background: [f32; 3],
    dl: &[TilePlanes],
    levers: &RasterLevers,
    entries: &mut Vec<SplatGrad>,
    out: &mut Vec<SplatGrad>,
) -> u64 {
    let tx = frame.tiles_x;
    entries.clear();
    entries.resize(bins.order.len(), SplatGrad::default());
    let mut chunks: Vec<&mut [SplatGrad]> = Vec::with_capacity(frame.tiles.len());
    let mut rest = &mut entries[..];
    for t in 0..frame.tiles.len() {
        let (head, tail) = rest.split_at_mut(bins.ranges[t + 1] - bins.ranges[t]);
        chunks.push(head);
        rest = tail;
    }
    let arch = Arch::new();
    let pairs = chunks
        .into_par_iter()
        .enumerate()
        .map_init(Scratch::default, |scratch, (t, chunk)| {
            if chunk.is_empty() {
                return 0;
            }
            let list = &bins.order[bins.ranges[t]..bins.ranges[t + 1]];
            pack_list(splats, list, &mut scratch.packed);
            let op = BackwardTile {
                list: &scratch.packed,
                origin: [((t % tx) * TILE) as f32, ((t / tx) * TILE) as f32],
                background,
                cells: &frame.cells[t],
                px: &frame.tiles[t],
                dl: &dl[t],
                acc: &mut scratch.acc,
                touched: &mut scratch.touched,
                out: chunk,
            };
            if levers.simd {
                arch.dispatch(op)
            } else {
                op.with_simd(pulp::Scalar)
            }
        })
        .sum();
    out.clear();
    out.resize(splats.len(), SplatGrad::default());
    for (&gi, g) in bins.order.iter().zip(entries.iter()) {
        out[gi as usize].add(g);
    }
    pairs
}
