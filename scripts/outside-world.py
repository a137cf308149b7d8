#!/usr/bin/env python3
"""A world written outside the project's generator, for scoring a configuration where it was not tuned.

`cac-train synth` builds its worlds from one recipe (Shenzhen's business districts, POI hot spots with five
demand profiles, a population of home / downtown / mall / airport / roaming drivers). A setting that wins only
because of that recipe would not show on the recipe's own seeds. This script writes `world.json` for the same
grid (a `city.json` of the preset, so that a published checkpoint can drive it) from a recipe of its own, with
nothing taken from the Rust generator but the file format: its own neighbourhoods and hot spots placed at
random, its own demand curves (night life, school runs, weekend markets, match days), its own trip lengths,
congestion, passenger patience and driver mix. `cac-train synth --world FILE` checks and simulates it.

  python3 scripts/outside-world.py --city runs/repro/synth/city.json --seed 7 --out runs/outside/world.json
  cac-train synth --world runs/outside/world.json --out runs/outside/synth

Standard library only; deterministic for a seed.
"""
import argparse
import json
import math
import random


def cells_of(city):
    rows, cols = city["rows"], city["cols"]
    blocked = set(city["inaccessible"])
    b = city["bbox"]
    lat_step = (b["max_lat"] - b["min_lat"]) / rows
    lng_step = (b["max_lng"] - b["min_lng"]) / cols

    def centre(i):
        r, c = divmod(i, cols)
        return (b["min_lat"] + (r + 0.5) * lat_step, b["min_lng"] + (c + 0.5) * lng_step)

    def cell_at(lat, lng):
        r = min(int((lat - b["min_lat"]) / lat_step), rows - 1)
        c = min(int((lng - b["min_lng"]) / lng_step), cols - 1)
        return r * cols + c

    open_cells = [i for i in range(rows * cols) if i not in blocked]
    return rows * cols, open_cells, centre, cell_at


def km(a, b):
    lat = math.radians((a[0] + b[0]) / 2)
    dy = (a[0] - b[0]) * 111.195
    dx = (a[1] - b[1]) * 111.195 * math.cos(lat)
    return math.hypot(dx, dy)


def curve(peaks, base):
    """24 hourly levels: a base plus Gaussian peaks (hour, width in hours, height), wrapping at midnight."""
    out = []
    for h in range(24):
        v = base
        for at, width, height in peaks:
            d = min(abs(h - at), 24 - abs(h - at))
            v += height * math.exp(-0.5 * (d / width) ** 2)
        out.append(round(v, 4))
    return out


# Demand curves of this city (names differ from the generator's on purpose: none is shared).
PROFILES = [
    ("offices", curve([(8.5, 1.0, 1.3), (17.5, 1.2, 1.5)], 0.1), [1.0, 1.0, 1.0, 0.95, 0.8, 0.25, 0.15]),
    ("nightlife", curve([(23.0, 2.0, 1.6), (1.5, 1.0, 0.8)], 0.05), [0.4, 0.4, 0.5, 0.7, 1.4, 1.8, 0.8]),
    ("schools", curve([(7.5, 0.6, 1.2), (15.5, 0.8, 1.0)], 0.05), [1.0, 1.0, 1.0, 1.0, 1.0, 0.1, 0.05]),
    ("markets", curve([(7.0, 1.5, 0.9), (11.0, 2.0, 0.6)], 0.1), [0.7, 0.7, 0.7, 0.7, 0.8, 1.6, 1.5]),
    ("transit", curve([(7.0, 1.5, 0.5), (19.0, 2.5, 0.4)], 0.5), [1.0, 1.0, 1.0, 1.0, 1.2, 0.9, 1.1]),
    ("matchday", curve([(21.5, 1.0, 2.5)], 0.02), [0.1, 0.1, 0.6, 0.1, 0.1, 1.5, 1.2]),
    ("residential", curve([(7.0, 1.5, 0.6), (19.5, 2.5, 0.5), (13.0, 3.0, 0.3)], 0.15),
     [1.0, 1.0, 1.0, 1.0, 1.0, 1.1, 1.05]),
]


def mean_level(name):
    hourly, daily = next((h, d) for n, h, d in PROFILES if n == name)
    return sum(hourly) / 24 * sum(daily) / 7


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--city", required=True, help="city.json of the grid (e.g. a shenzhen synth's)")
    ap.add_argument("--preset", default="shenzhen", help="the preset whose grid --city is")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--drivers", type=int, default=3000)
    ap.add_argument("--days", type=int, default=28)
    ap.add_argument("--passengers-per-driver-day", type=float, default=16.0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    rng = random.Random(a.seed)
    city = json.load(open(a.city))
    n, open_cells, centre, cell_at = cells_of(city)

    # Neighbourhoods: where people live, and so the background demand and the drivers' homes.
    hoods = [(centre(rng.choice(open_cells)), rng.uniform(1.5, 5.0), rng.uniform(0.3, 1.0)) for _ in range(14)]
    background = [0.0] * n
    for i in open_cells:
        p = centre(i)
        background[i] = 0.03 + sum(w * math.exp(-0.5 * (km(p, c) / r) ** 2) for c, r, w in hoods)

    # Hot spots at random open cells, each with a curve of this city.
    kinds = ["offices"] * 5 + ["nightlife"] * 4 + ["schools"] * 3 + ["markets"] * 3 + ["matchday"] * 1
    hotspots = []
    for k, profile in enumerate(kinds):
        lat, lng = centre(rng.choice(open_cells))
        hotspots.append({"name": f"{profile}-{k}", "lat": lat, "lng": lng, "radius_km": rng.uniform(0.4, 1.6),
                         "peak_per_hour": rng.uniform(10.0, 45.0), "profile": profile})
    # The grid's POIs keep a hot spot each (the simulator counts pickups by POI kind), with this city's sizes.
    pois = []
    for p in city["pois"]:
        cell = cell_at(p["lat"], p["lng"])
        pois.append({"name": p["name"], "kind": p["kind"], "cell": cell, "hotspot": len(hotspots)})
        big = p["kind"] in ("airport", "train_station")
        hotspots.append({"name": p["name"], "lat": p["lat"], "lng": p["lng"], "radius_km": 0.6,
                         "peak_per_hour": rng.uniform(30.0, 90.0) if big else rng.uniform(5.0, 20.0),
                         "profile": "transit" if big else rng.choice(["markets", "nightlife", "transit"])})

    # Demand level: the week's mean passengers a day set by the fleet (approximate: each bump's cells summed
    # over a 3-sigma disc, each curve's mean level).
    cell_km = city["cell_m"] / 1000.0
    daily = 24 * mean_level("residential") * sum(background)
    for h in hotspots:
        area = 2 * math.pi * (h["radius_km"] / cell_km) ** 2
        daily += 24 * mean_level(h["profile"]) * h["peak_per_hour"] * area
    scale = a.passengers_per_driver_day * a.drivers * 6 / 7 / daily
    background = [v * scale for v in background]
    for h in hotspots:
        h["peak_per_hour"] *= scale

    # Trips: mostly toward where people live and work, shorter than the generator's.
    attract = [0.0] * n
    for i in open_cells:
        p = centre(i)
        attract[i] = background[i] + sum(
            h["peak_per_hour"] * math.exp(-0.5 * (km(p, (h["lat"], h["lng"])) / h["radius_km"]) ** 2)
            for h in hotspots)
    airports = [q["cell"] for q in pois if q["kind"] == "airport"]

    # Drivers of this city: more roamers, fewer home-zone drivers, no downtown archetype centres of Shenzhen.
    home_w = [background[i] for i in open_cells]
    spots = [cell_at(h["lat"], h["lng"]) for h in hotspots]
    spots = [c for c in spots if c in set(open_cells)]
    malls = [q["cell"] for q in pois if q["kind"] == "shopping_mall"]
    drivers = []
    for k in range(a.drivers):
        u = rng.random()
        home = rng.choices(open_cells, weights=home_w)[0]
        if u < 0.30:
            arche, zone, radius = "home", home, rng.randint(2, 7)
        elif u < 0.50:
            arche, zone, radius = "downtown", rng.choice(spots), rng.randint(2, 5)
        elif u < 0.58 and malls:
            arche, zone, radius = "mall", rng.choice(malls), 3
        elif u < 0.63 and airports:
            arche, zone, radius = "airport", rng.choice(airports), 1
        else:
            arche, zone, radius = "roamer", home, rng.randint(8, 14)
        v = rng.random()
        if v < 0.4:
            start, length = rng.uniform(5.0, 7.5), rng.uniform(8.0, 10.5)
        elif v < 0.7:
            start, length = rng.uniform(10.0, 13.0), rng.uniform(7.0, 9.5)
        else:
            start, length = rng.uniform(16.0, 18.5), rng.uniform(5.0, 5.4)
        start_min = int(start * 60)
        drivers.append({"plate": f"H{k + 1:05d}", "archetype": arche, "zone_cell": zone, "zone_radius": radius,
                        "proficiency": rng.betavariate(2.5, 2.0), "shift_start_min": start_min,
                        "shift_len_min": min(int(length * 60), 24 * 60 - 1 - start_min),
                        "day_off": rng.randrange(7), "patience_min": rng.uniform(4.0, 12.0)})

    speeds = curve([(8.0, 1.2, -14.0), (18.0, 1.5, -16.0), (3.0, 3.0, 6.0)], 34.0)
    world = {
        "format_version": 1, "preset": a.preset, "seed": a.seed, "start_date": "2016-07-04", "days": a.days,
        "timezone": city["timezone"], "fare": city["fare"],
        "passenger_max_wait_min": 8.0, "pickup_prob_per_min": 0.6, "tick_secs": 60,
        "demand": {"profiles": [{"name": nm, "hourly": h, "daily": d} for nm, h, d in PROFILES],
                   "background_profile": "residential", "background_per_hour": background,
                   "hotspots": hotspots, "hotspot_cells": []},
        "pois": pois,
        "trips": {"attract": attract, "distance_scale_km": 3.6, "airport_distance_scale_km": 15.0,
                  "airport_cells": airports},
        "speeds": {"occupied_kmh": speeds, "seeking_factor": 0.6},
        "gps": {"sample_secs": 30, "noise_m": 20.0, "defect_rate": 0.01},
        "drivers": drivers,
    }
    with open(a.out, "w") as f:
        json.dump(world, f)
    print(f"outside-world: {len(hotspots)} hot spots, {a.drivers} drivers x {a.days} days, "
          f"demand x {scale:.3f} -> {a.out}")


if __name__ == "__main__":
    main()
