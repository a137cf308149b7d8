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

-- Rebuilds `parent` (its rows already logged moved into their days) as a table partitioned by day of `time_column`,
-- with the index `time_index` on that column.
CREATE FUNCTION cac_partition_by_day(parent TEXT, time_column TEXT, time_index TEXT) RETURNS VOID
LANGUAGE plpgsql AS $$
DECLARE
    old TEXT := parent || '_unpartitioned';
    d BIGINT;
BEGIN
    EXECUTE format('ALTER TABLE %I RENAME TO %I', parent, old);
    EXECUTE format('DROP INDEX IF EXISTS %I', time_index);
    EXECUTE format('CREATE TABLE %I (LIKE %I INCLUDING DEFAULTS) PARTITION BY RANGE (%I)', parent, old, time_column);
    EXECUTE format('CREATE INDEX %I ON %I (%I)', time_index, parent, time_column);
    FOR d IN EXECUTE format('SELECT DISTINCT floor(%I / 86400000.0)::BIGINT FROM %I', time_column, old) LOOP
        PERFORM cac_day_partition(parent, d);
    END LOOP;
    EXECUTE format('INSERT INTO %I SELECT * FROM %I', parent, old);
    EXECUTE format('DROP TABLE %I', old);
END
$$;

SELECT cac_partition_by_day('decisions', 'decided_at_ms', 'decisions_decided_at');
SELECT cac_partition_by_day('outcomes', 'occurred_at_ms', 'outcomes_occurred_at');
DROP FUNCTION cac_partition_by_day(TEXT, TEXT, TEXT);
