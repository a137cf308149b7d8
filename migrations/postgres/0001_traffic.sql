-- Traffic-feature store (DESIGN.md §6). Cells are (cell_row, cell_col) of the city grid, slot 0..288, day 0..7.
CREATE TABLE IF NOT EXISTS traffic_profile (
    cell_row     INTEGER NOT NULL,
    cell_col     INTEGER NOT NULL,
    slot         INTEGER NOT NULL,
    day          INTEGER NOT NULL,
    demand       REAL    NOT NULL,
    volume       REAL    NOT NULL,
    speed_kmh    REAL    NOT NULL,
    wait_minutes REAL    NOT NULL,
    PRIMARY KEY (cell_row, cell_col, slot, day)
);

-- Live observations: one row per (cell, slot, day), the newest event time wins. A NULL channel falls back to
-- the profile value at read time.
CREATE TABLE IF NOT EXISTS traffic_live (
    cell_row      INTEGER NOT NULL,
    cell_col      INTEGER NOT NULL,
    slot          INTEGER NOT NULL,
    day           INTEGER NOT NULL,
    event_time_ms BIGINT  NOT NULL,
    demand        REAL,
    volume        REAL,
    speed_kmh     REAL,
    wait_minutes  REAL,
    received_ms   BIGINT  NOT NULL,
    PRIMARY KEY (cell_row, cell_col, slot, day)
);

CREATE INDEX IF NOT EXISTS traffic_live_event_time ON traffic_live (event_time_ms);
-- Snapshot refreshes read what was written since their last look.
CREATE INDEX IF NOT EXISTS traffic_live_received ON traffic_live (received_ms);

-- key/value facts about the store: profile_version (bumped by every import), profile_city, profile_source.
CREATE TABLE IF NOT EXISTS store_meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
