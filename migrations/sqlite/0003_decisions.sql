-- The decision log (docs/design.md §6.3): one row per served state, appended in batches off the request path.
-- p0 .. p9 are the served distribution in action order (N, NE, E, SE, S, SW, W, NW, STAY, PICKUP as
-- cac_core::action names them); `action` is the move the vehicle was told (the sampled one when
-- `sampled`, else the most likely) and `propensity` its probability.
CREATE TABLE IF NOT EXISTS decisions (
    decided_at_ms    BIGINT  NOT NULL,
    request_id       TEXT    NOT NULL,
    state_index      INTEGER NOT NULL,
    vehicle_id       TEXT,
    cell             INTEGER NOT NULL,
    slot             INTEGER NOT NULL,
    day              INTEGER NOT NULL,
    feature_source   TEXT    NOT NULL,
    features_missing INTEGER NOT NULL,
    features_stale   INTEGER NOT NULL,
    model_name       TEXT    NOT NULL,
    model_version    TEXT    NOT NULL,
    p0 REAL NOT NULL, p1 REAL NOT NULL, p2 REAL NOT NULL, p3 REAL NOT NULL, p4 REAL NOT NULL,
    p5 REAL NOT NULL, p6 REAL NOT NULL, p7 REAL NOT NULL, p8 REAL NOT NULL, p9 REAL NOT NULL,
    action           INTEGER NOT NULL,
    sampled          INTEGER NOT NULL,
    propensity       REAL    NOT NULL
);

CREATE INDEX IF NOT EXISTS decisions_decided_at ON decisions (decided_at_ms);
