-- Fleet deployment (docs/design.md §6.2): published checkpoints, the desired deployment of each model name,
-- and each replica's heartbeat. Times are unix milliseconds.

-- A published checkpoint version: its manifest.json as written by the trainer.
CREATE TABLE IF NOT EXISTS model_versions (
    name            TEXT   NOT NULL,
    version         TEXT   NOT NULL,
    manifest        TEXT   NOT NULL,
    published_by    TEXT   NOT NULL,
    published_at_ms BIGINT NOT NULL,
    PRIMARY KEY (name, version)
);

-- The weight files of a published version, with the sha256 the publisher computed.
CREATE TABLE IF NOT EXISTS model_files (
    name    TEXT NOT NULL,
    version TEXT NOT NULL,
    file    TEXT NOT NULL,
    sha256  TEXT NOT NULL,
    bytes   BLOB NOT NULL,
    PRIMARY KEY (name, version, file),
    FOREIGN KEY (name, version) REFERENCES model_versions (name, version)
);

-- What every replica serving a model name should serve. `revision` grows with every change, so a replica
-- knows whether it has acted on the newest one; a canary version answers `canary_share` of the vehicles.
CREATE TABLE IF NOT EXISTS deployments (
    name           TEXT   PRIMARY KEY,
    version        TEXT   NOT NULL,
    canary_version TEXT,
    canary_share   REAL   NOT NULL DEFAULT 0,
    revision       BIGINT NOT NULL,
    updated_by     TEXT   NOT NULL,
    updated_at_ms  BIGINT NOT NULL
);

-- One row per replica, upserted every heartbeat: what it serves and whether it could follow the deployment.
CREATE TABLE IF NOT EXISTS replicas (
    replica_id      TEXT   PRIMARY KEY,
    started_at_ms   BIGINT NOT NULL,
    heartbeat_at_ms BIGINT NOT NULL,
    model_name      TEXT   NOT NULL,
    model_version   TEXT   NOT NULL,
    revision        BIGINT NOT NULL,
    status          TEXT   NOT NULL,
    snapshot_age_ms BIGINT,
    error           TEXT
);
