//! A picture of the viewpoint set: top and side views of the tiles, the
//! damage sites, the candidate and the evaluation cameras.

use std::path::Path;

use nalgebra::{Point3, Vector3};
use plotters::prelude::*;

use crate::scene::Scene;
use crate::viewpoints::ViewpointSet;

/// Writes a PNG with top (x–y) and side (x–z) views.
pub fn plot_viewpoints(path: &Path, scene: &Scene, set: &ViewpointSet) -> anyhow::Result<()> {
    pictures::plot(path, (1400, 700), |root| {
        root.fill(&WHITE)?;
        let (left, right) = root.split_horizontally(700);
        let cams: Vec<Point3<f64>> = set
            .candidates
            .iter()
            .map(|c| Point3::from(c.world_from_camera.translation.vector))
            .collect();
        let evals: Vec<Point3<f64>> = set
            .evaluation
            .iter()
            .map(|c| Point3::from(c.world_from_camera.translation.vector))
            .collect();
        let fwd =
            |r: &crate::viewpoints::Reachable| r.world_from_camera.rotation * Vector3::z() * 0.04;
        let sites = scene.damage_sites();
        for (area, (ax, ay), title) in [
            (&left, (0usize, 1usize), "top view (x, y) [m]"),
            (&right, (0, 2), "side view (x, z) [m]"),
        ] {
            let all: Vec<&Point3<f64>> = cams.iter().chain(&evals).chain(&sites).collect();
            let lo = |i: usize| all.iter().map(|p| p[i]).fold(f64::INFINITY, f64::min) - 0.05;
            let hi = |i: usize| all.iter().map(|p| p[i]).fold(f64::NEG_INFINITY, f64::max) + 0.05;
            let mut chart = ChartBuilder::on(area)
                .caption(format!("{} — {title}", scene.name), ("sans-serif", 22))
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(48)
                .build_cartesian_2d(lo(ax).min(-0.05)..hi(ax), lo(ay).min(-0.02)..hi(ay))?;
            chart
                .configure_mesh()
                .label_style(("sans-serif", 14))
                .draw()?;
            for tile in &scene.tiles {
                let h = tile.half;
                let corners = [
                    (-1.0, -1.0),
                    (1.0, -1.0),
                    (1.0, 1.0),
                    (-1.0, 1.0),
                    (-1.0, -1.0),
                ];
                let ring: Vec<(f64, f64)> = corners
                    .iter()
                    .map(|&(sx, sy)| {
                        let p = tile.world_from_tile * Point3::new(sx * h.x, sy * h.y, h.z);
                        (p[ax], p[ay])
                    })
                    .collect();
                chart.draw_series(std::iter::once(PathElement::new(
                    ring,
                    BLACK.stroke_width(1),
                )))?;
            }
            let base = (0.0, 0.0);
            chart
                .draw_series(std::iter::once(Circle::new(base, 6, BLACK.filled())))?
                .label("arm base")
                .legend(|(x, y)| Circle::new((x, y), 5, BLACK.filled()));
            chart
                .draw_series(
                    sites
                        .iter()
                        .map(|p| TriangleMarker::new((p[ax], p[ay]), 7, RED.filled())),
                )?
                .label("damage (ROI)")
                .legend(|(x, y)| TriangleMarker::new((x, y), 6, RED.filled()));
            chart.draw_series(set.candidates.iter().zip(&cams).map(|(r, p)| {
                let f = fwd(r);
                PathElement::new(
                    vec![(p[ax], p[ay]), (p[ax] + f[ax], p[ay] + f[ay])],
                    BLUE.mix(0.5).stroke_width(1),
                )
            }))?;
            chart
                .draw_series(
                    cams.iter()
                        .map(|p| Circle::new((p[ax], p[ay]), 4, BLUE.filled())),
                )?
                .label(format!("candidates ({})", cams.len()))
                .legend(|(x, y)| Circle::new((x, y), 4, BLUE.filled()));
            chart
                .draw_series(
                    evals
                        .iter()
                        .map(|p| Cross::new((p[ax], p[ay]), 6, MAGENTA.stroke_width(2))),
                )?
                .label(format!("evaluation ({})", evals.len()))
                .legend(|(x, y)| Cross::new((x, y), 5, MAGENTA.stroke_width(2)));
            pictures::legend(&mut chart)?;
        }
        Ok(())
    })
}
