-- The decision log and the outcomes, partitioned by UTC day (docs/design.md §6.3): at 10,000 vehicles asking
-- every 10 s the log takes 86 M rows a day, and retention then drops a day's partition (a catalog change)
-- instead of a DELETE that scans, logs and bloats. Partitions are named <table>_YYYYMMDD and hold
-- [day * 86400000, (day + 1) * 86400000) of the table's time column (ms since the epoch, UTC); writers create
-- the partition of a day before its first row (cac_day_partition), so there is no default partition.

-- Creates the day's partition of `parent` unless it exists. Replicas may race to create one: the loser's
-- error is the winner's success.
CREATE FUNCTION cac_day_partition(parent TEXT, day BIGINT) RETURNS VOID LANGUAGE plpgsql AS $$
DECLARE
    name TEXT := parent || '_' || to_char(TIMESTAMP '1970-01-01' + day * INTERVAL '1 day', 'YYYYMMDD');
BEGIN
    IF to_regclass(quote_ident(name)) IS NOT NULL THEN
        RETURN;
    END IF;
    EXECUTE format('CREATE TABLE IF NOT EXISTS %I PARTITION OF %I FOR VALUES FROM (%s) TO (%s)',
                   name, parent, day * 86400000, (day + 1) * 86400000);
EXCEPTION WHEN duplicate_table OR unique_violation THEN
    NULL;
END
$$;

-- The rows already logged move into their days' partitions.
ALTER TABLE decisions RENAME TO decisions_unpartitioned;
DROP INDEX IF EXISTS decisions_decided_at;
CREATE TABLE decisions (LIKE decisions_unpartitioned INCLUDING DEFAULTS) PARTITION BY RANGE (decided_at_ms);
CREATE INDEX decisions_decided_at ON decisions (decided_at_ms);
DO $$
DECLARE d BIGINT;
BEGIN
    FOR d IN SELECT DISTINCT floor(decided_at_ms / 86400000.0)::BIGINT FROM decisions_unpartitioned LOOP
        PERFORM cac_day_partition('decisions', d);
    END LOOP;
END
$$;
INSERT INTO decisions SELECT * FROM decisions_unpartitioned;
DROP TABLE decisions_unpartitioned;

ALTER TABLE outcomes RENAME TO outcomes_unpartitioned;
DROP INDEX IF EXISTS outcomes_occurred_at;
CREATE TABLE outcomes (LIKE outcomes_unpartitioned INCLUDING DEFAULTS) PARTITION BY RANGE (occurred_at_ms);
CREATE INDEX outcomes_occurred_at ON outcomes (occurred_at_ms);
DO $$
DECLARE d BIGINT;
BEGIN
    FOR d IN SELECT DISTINCT floor(occurred_at_ms / 86400000.0)::BIGINT FROM outcomes_unpartitioned LOOP
        PERFORM cac_day_partition('outcomes', d);
    END LOOP;
END
$$;
INSERT INTO outcomes SELECT * FROM outcomes_unpartitioned;
DROP TABLE outcomes_unpartitioned;
