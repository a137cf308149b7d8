-- Outcomes (docs/serving.md, "Outcomes"): what followed a served decision, reported by the vehicle or its
-- dispatcher. `kind` is pickup, abandoned or shift_ended; `request_id` names the decision's request when the
-- reporter kept it (else export joins the vehicle's newest decision before `occurred_at_ms`); `cell` is
-- row * cols + col where it happened; `fare` only for a pickup. Kept as long as the decision log.
CREATE TABLE IF NOT EXISTS outcomes (
    reported_at_ms BIGINT  NOT NULL,
    occurred_at_ms BIGINT  NOT NULL,
    vehicle_id     TEXT    NOT NULL,
    kind           TEXT    NOT NULL,
    request_id     TEXT,
    cell           INTEGER,
    fare           REAL
);

CREATE INDEX IF NOT EXISTS outcomes_occurred_at ON outcomes (occurred_at_ms);
