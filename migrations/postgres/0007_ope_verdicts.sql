-- The off-policy gate's verdicts (docs/serving.md, "The off-policy gate"): the newest check of each candidate
-- version against an off-policy report, passed or refused with the reason, whether it came from
-- `cac-server deploy --require-ope` or the admin API. Seek minutes; NULL where the report had no number.
-- The fleet view and the operator console show them beside the live model's own mean seek.
CREATE TABLE IF NOT EXISTS ope_verdicts (
    name               TEXT    NOT NULL,
    version            TEXT    NOT NULL,
    estimator          TEXT    NOT NULL,
    passed             BOOLEAN NOT NULL,
    reason             TEXT    NOT NULL,
    logs               BIGINT  NOT NULL,
    candidate_estimate DOUBLE PRECISION,
    candidate_high     DOUBLE PRECISION,
    live_mean          DOUBLE PRECISION,
    checked_by         TEXT    NOT NULL,
    checked_at_ms      BIGINT  NOT NULL,
    PRIMARY KEY (name, version)
);
