//! City presets: the grid, its inaccessible areas and POIs, and the geography that demand and drivers follow.
use anyhow::{bail, Result};

use super::demand::{Blob, Hotspot};
use cac_core::city::{BBox, Cell, City, FareRule, Poi, PoiKind};

/// Everything a preset fixes about a city before any random draw.
pub struct Preset {
    pub city: City,
    /// Passenger origin density outside the hot spots.
    pub population: Vec<Blob>,
    /// Where drivers live (comfort zones of home drivers); deliberately not where all the demand is.
    pub homes: Vec<Blob>,
    /// Hot spots besides the POIs (business districts, industrial parks, nightlife).
    pub hotspots: Vec<Hotspot>,
    /// Centres that downtown drivers work around.
    pub downtown: Vec<(f64, f64)>,
    pub default_drivers: usize,
    pub default_days: u32,
}

pub fn by_name(name: &str) -> Result<Preset> {
    match name {
        "shenzhen" => Ok(shenzhen()),
        "tiny" => Ok(tiny()),
        other => bail!("unknown preset {other:?} (known: shenzhen, tiny)"),
    }
}

fn poi(name: &str, kind: PoiKind, lat: f64, lng: f64) -> Poi {
    Poi {
        name: name.into(),
        kind,
        lat,
        lng,
    }
}

fn blob(lat: f64, lng: f64, radius_km: f64, weight: f64) -> Blob {
    Blob {
        lat,
        lng,
        radius_km,
        weight,
    }
}

fn hotspot(name: &str, lat: f64, lng: f64, radius_km: f64, peak: f64, profile: &str) -> Hotspot {
    Hotspot {
        name: name.into(),
        lat,
        lng,
        radius_km,
        peak_per_hour: peak,
        profile: profile.into(),
    }
}

/// Builds a city whose blocked cells are those whose centre satisfies `blocked`; POI cells are always open, and
/// open cells cut off from the largest open area are closed (no taxi could reach them).
fn build_city(
    name: &str,
    bbox: BBox,
    rows: u32,
    cols: u32,
    pois: Vec<Poi>,
    blocked: impl Fn(f64, f64) -> bool,
) -> City {
    let probe = City::new(
        name,
        bbox,
        1000.0,
        rows,
        cols,
        "Asia/Shanghai",
        vec![],
        FareRule::shenzhen(),
        vec![],
    )
    .expect("preset grid is valid");
    let poi_cells: Vec<Cell> = pois
        .iter()
        .map(|p| {
            probe
                .cell_at(p.lat, p.lng)
                .expect("POI inside the preset bbox")
        })
        .collect();
    let mut open: Vec<bool> = (0..probe.num_cells())
        .map(|id| {
            let c = probe.cell_of_id(id);
            let (lat, lng) = probe.cell_center(c);
            !blocked(lat, lng) || poi_cells.contains(&c)
        })
        .collect();
    keep_largest_component(&probe, &mut open);
    let inaccessible = (0..probe.num_cells())
        .filter(|&i| !open[i as usize])
        .collect();
    let (c0, c1) = (
        probe.cell_center(Cell { row: 0, col: 0 }),
        probe.cell_center(Cell { row: 0, col: 1 }),
    );
    let r1 = probe.cell_center(Cell { row: 1, col: 0 });
    let cell_m = 500.0 * (City::distance_km(c0, c1) + City::distance_km(c0, r1));
    City::new(
        name,
        bbox,
        cell_m.round(),
        rows,
        cols,
        "Asia/Shanghai",
        pois,
        FareRule::shenzhen(),
        inaccessible,
    )
    .expect("preset city is valid")
}

fn keep_largest_component(city: &City, open: &mut [bool]) {
    let n = open.len();
    let mut label = vec![usize::MAX; n];
    let mut sizes = Vec::new();
    for start in 0..n {
        if !open[start] || label[start] != usize::MAX {
            continue;
        }
        let id = sizes.len();
        let mut stack = vec![start];
        label[start] = id;
        let mut size = 0;
        while let Some(i) = stack.pop() {
            size += 1;
            let c = city.cell_of_id(i as u32);
            for (dr, dc) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                if let Some(nb) = city.offset(c, dr, dc) {
                    let j = city.cell_id(nb) as usize;
                    if open[j] && label[j] == usize::MAX {
                        label[j] = id;
                        stack.push(j);
                    }
                }
            }
        }
        sizes.push(size);
    }
    let Some(best) = (0..sizes.len()).max_by_key(|&i| sizes[i]) else {
        return;
    };
    for i in 0..n {
        if open[i] && label[i] != best {
            open[i] = false;
        }
    }
}

fn in_disc(lat: f64, lng: f64, centre: (f64, f64), radius_km: f64) -> bool {
    City::distance_km((lat, lng), centre) < radius_km
}

/// A Shenzhen-like city: 40 x 50 cells of about 1.1 x 1.2 km, sea to the west and south, Hong Kong (outside
/// the city) to the south, two mountain parks inland, and the paper's 21 POIs.
pub fn shenzhen() -> Preset {
    use PoiKind::*;
    let pois = vec![
        poi("Bao'an International Airport", Airport, 22.639, 113.811),
        poi("Shenzhen Railway Station", TrainStation, 22.532, 114.118),
        poi("Shenzhen North Station", TrainStation, 22.609, 114.029),
        poi("Futian Station", TrainStation, 22.537, 114.055),
        poi("Shenzhen West Station", TrainStation, 22.528, 113.907),
        poi("Shenzhen East Station", TrainStation, 22.603, 114.120),
        poi("MixC Luohu", ShoppingMall, 22.539, 114.110),
        poi("Coastal City", ShoppingMall, 22.517, 113.936),
        poi("COCO Park", ShoppingMall, 22.533, 114.057),
        poi("Dongmen", ShoppingMall, 22.546, 114.121),
        poi("Huaqiangbei", ShoppingMall, 22.545, 114.087),
        poi("Bao'an Hai'ya Mall", ShoppingMall, 22.556, 113.885),
        poi("Luohu Port", Port, 22.531, 114.113),
        poi("Huanggang Port", Port, 22.525, 114.077),
        poi("Futian Port", Port, 22.517, 114.067),
        poi("Shekou Port", Port, 22.484, 113.913),
        poi("Shenzhen Bay Port", Port, 22.504, 113.946),
        poi(
            "Peking University Shenzhen Hospital",
            Hospital,
            22.553,
            114.050,
        ),
        poi("Shenzhen People's Hospital", Hospital, 22.556, 114.108),
        poi(
            "Shenzhen Second People's Hospital",
            Hospital,
            22.560,
            114.085,
        ),
        poi("Nanshan Hospital", Hospital, 22.534, 113.922),
    ];
    let bbox = BBox {
        min_lat: 22.45,
        min_lng: 113.75,
        max_lat: 22.85,
        max_lng: 114.35,
    };
    let blocked = |lat: f64, lng: f64| {
        let west_sea = lng < 113.775 + (22.70 - lat).max(0.0) * 0.45;
        let shekou_south = lat < 22.475 && lng < 113.95;
        let deep_bay = lat < 22.505 && lng > 113.95 && lng < 114.03;
        let hong_kong =
            (lat < 22.525 && lng >= 114.03) || (lat < 22.545 && lng > 114.14 && lng < 114.23);
        let mirs_bay = (lat < 22.58 && lng > 114.24) || (lat < 22.62 && lng > 114.31);
        let tanglang_mountain = in_disc(lat, lng, (22.605, 113.99), 2.3);
        let wutong_mountain = in_disc(lat, lng, (22.585, 114.19), 2.6);
        west_sea
            || shekou_south
            || deep_bay
            || hong_kong
            || mirs_bay
            || tanglang_mountain
            || wutong_mountain
    };
    let city = build_city("shenzhen-synthetic", bbox, 40, 50, pois, blocked);
    Preset {
        city,
        population: vec![
            blob(22.540, 114.055, 2.5, 3.0),
            blob(22.545, 114.115, 2.5, 3.0),
            blob(22.530, 113.930, 3.0, 2.5),
            blob(22.570, 113.880, 3.0, 2.0),
            blob(22.655, 114.030, 3.5, 1.5),
            blob(22.720, 114.250, 3.5, 1.5),
            blob(22.610, 114.120, 3.0, 1.5),
            blob(22.730, 113.830, 4.0, 1.0),
            blob(22.760, 113.930, 3.5, 0.6),
        ],
        homes: vec![
            blob(22.650, 114.040, 3.0, 2.0),
            blob(22.610, 114.120, 3.0, 2.0),
            blob(22.590, 113.870, 3.0, 1.5),
            blob(22.710, 114.240, 3.0, 1.5),
            blob(22.560, 114.130, 2.0, 1.0),
            blob(22.700, 113.860, 3.0, 1.0),
        ],
        hotspots: vec![
            hotspot("Futian CBD", 22.538, 114.057, 1.2, 60.0, "commute"),
            hotspot(
                "Luohu business district",
                22.545,
                114.110,
                1.2,
                45.0,
                "commute",
            ),
            hotspot(
                "Nanshan Science Park",
                22.540,
                113.950,
                1.2,
                55.0,
                "commute",
            ),
            hotspot("Shekou nightlife", 22.490, 113.920, 1.0, 30.0, "evening"),
            hotspot(
                "Bao'an industrial zone",
                22.700,
                113.850,
                1.5,
                30.0,
                "commute",
            ),
            hotspot("Longgang centre", 22.720, 114.245, 1.5, 25.0, "commute"),
        ],
        downtown: vec![(22.540, 114.060), (22.545, 114.110), (22.545, 114.087)],
        default_drivers: 600,
        default_days: 7,
    }
}

/// A 10 x 12 test city (~1 km cells): sea in the south-west corner, a 2 x 2 mountain, five POIs, a downtown.
pub fn tiny() -> Preset {
    use PoiKind::*;
    let (lat0, lng0, dlat, dlng) = (22.50, 114.00, 0.009, 0.0097);
    let at = |r: f64, c: f64| (lat0 + (r + 0.5) * dlat, lng0 + (c + 0.5) * dlng);
    let p = |name: &str, kind, r, c| {
        let (lat, lng) = at(r, c);
        poi(name, kind, lat, lng)
    };
    let pois = vec![
        p("Airport", Airport, 8.0, 1.0),
        p("Station", TrainStation, 5.0, 9.0),
        p("Mall", ShoppingMall, 3.0, 6.0),
        p("Hospital", Hospital, 6.0, 6.0),
        p("Port", Port, 1.0, 10.0),
    ];
    let bbox = BBox {
        min_lat: lat0,
        min_lng: lng0,
        max_lat: lat0 + 10.0 * dlat,
        max_lng: lng0 + 12.0 * dlng,
    };
    let blocked = move |lat: f64, lng: f64| {
        let r = (lat - lat0) / dlat;
        let c = (lng - lng0) / dlng;
        let sea = r + c < 4.0;
        let mountain = (5.0..7.0).contains(&r) && (3.0..5.0).contains(&c);
        sea || mountain
    };
    let city = build_city("tiny-synthetic", bbox, 10, 12, pois, blocked);
    let (dl, dg) = at(4.0, 5.0);
    let (ol, og) = at(7.0, 10.0);
    Preset {
        city,
        population: vec![blob(dl, dg, 2.0, 2.0), blob(ol, og, 2.0, 1.0)],
        homes: vec![
            blob(ol, og, 2.0, 1.0),
            blob(at(2.0, 8.0).0, at(2.0, 8.0).1, 2.0, 1.0),
        ],
        hotspots: vec![hotspot("Downtown", dl, dg, 1.0, 40.0, "commute")],
        downtown: vec![(dl, dg)],
        default_drivers: 30,
        default_days: 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shenzhen_has_21_open_pois_and_blocked_sea_and_mountain() {
        let p = shenzhen();
        let c = &p.city;
        assert_eq!((c.rows, c.cols), (40, 50));
        assert_eq!(c.pois.len(), 21);
        for poi in &c.pois {
            assert!(
                c.is_accessible(c.cell_at(poi.lat, poi.lng).unwrap()),
                "{}",
                poi.name
            );
        }
        let open = |lat, lng| c.is_accessible(c.cell_at(lat, lng).unwrap());
        assert!(!open(22.70, 113.76), "west sea");
        assert!(!open(22.49, 114.10), "Hong Kong");
        assert!(!open(22.605, 113.99), "mountain park");
        assert!(open(22.54, 114.06), "Futian");
        let blocked = c.inaccessible.len() as f64 / c.num_cells() as f64;
        assert!((0.1..0.4).contains(&blocked), "{blocked}");
        assert!((1000.0..1300.0).contains(&c.cell_m));
    }

    #[test]
    fn tiny_is_connected_and_has_blocked_cells() {
        let p = tiny();
        assert!(!p.city.inaccessible.is_empty());
        assert_eq!(p.city.pois.len(), 5);
    }
}
