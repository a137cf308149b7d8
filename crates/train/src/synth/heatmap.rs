//! `demand.png`: the weekly mean passenger demand per cell, inaccessible cells grey, POIs ringed.
use std::path::Path;

use anyhow::Result;

use super::world::World;
use crate::plot::{heatmap, Heatmap};
use cac_core::city::City;

pub fn write_demand_png(path: &Path, city: &City, world: &World) -> Result<()> {
    let mean = world.demand.weekly_mean_per_hour();
    let values: Vec<Vec<f64>> = (0..city.rows)
        .map(|r| {
            (0..city.cols)
                .map(|c| mean[(r * city.cols + c) as usize])
                .collect()
        })
        .collect();
    let masked: Vec<(u32, u32)> = city
        .inaccessible
        .iter()
        .map(|&id| {
            let c = city.cell_of_id(id);
            (c.row, c.col)
        })
        .collect();
    let markers: Vec<(u32, u32)> = city
        .pois
        .iter()
        .filter_map(|p| city.cell_at(p.lat, p.lng))
        .map(|c| (c.row, c.col))
        .collect();
    heatmap(
        path,
        &Heatmap {
            title: "Synthetic passenger demand (mean passengers/hour per cell)",
            values: &values,
            masked: &masked,
            markers: &markers,
            cell_px: 14,
        },
    )
}
