-- Live events (docs/serving.md, "Live events"): what the fleet's feed saw happen, one row per event, the raw
-- input of schema v3's live windows (cac_core::live). `kind` is pickup, dropoff or vacant; `slot` the absolute
-- slot (local date * 288 + slot of the day); `vehicle_id` names the vehicle ('' when the reporter gave none;
-- required for vacant). The key makes a retried report idempotent. Kept for the longest window and a slot.
CREATE TABLE IF NOT EXISTS live_events (
    kind          TEXT    NOT NULL,
    cell_row      INTEGER NOT NULL,
    cell_col      INTEGER NOT NULL,
    event_time_ms BIGINT  NOT NULL,
    vehicle_id    TEXT    NOT NULL,
    slot          BIGINT  NOT NULL,
    received_ms   BIGINT  NOT NULL,
    PRIMARY KEY (kind, cell_row, cell_col, event_time_ms, vehicle_id)
);

CREATE INDEX IF NOT EXISTS live_events_received ON live_events (received_ms);
CREATE INDEX IF NOT EXISTS live_events_event_time ON live_events (event_time_ms);
