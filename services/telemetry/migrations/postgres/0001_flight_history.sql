-- skylane flight history, schema version 1 (PostgreSQL). The same tables as
-- ../sqlite/0001_flight_history.sql; docs/flight-history.md describes every column.

-- Every ended flight: one row, its figures as the ground judged them.
CREATE TABLE flights (
    drone_id          TEXT    NOT NULL,
    flight_id         TEXT    NOT NULL,
    route             TEXT    NOT NULL,
    route_known       BIGINT  NOT NULL,
    model_version     BIGINT,
    model_sha256      TEXT,
    started_unix_ms   BIGINT  NOT NULL,
    ended_unix_ms     BIGINT  NOT NULL,
    outcome           TEXT    NOT NULL,
    outcome_detail    TEXT,
    drone_outcome     TEXT,
    mwmd_m            DOUBLE PRECISION,
    mctd_m            DOUBLE PRECISION,
    xtd_m             DOUBLE PRECISION,
    max_cross_track_m DOUBLE PRECISION,
    waypoints_passed  BIGINT,
    samples           BIGINT  NOT NULL,
    missing           BIGINT  NOT NULL,
    late              BIGINT  NOT NULL,
    duplicates        BIGINT  NOT NULL,
    shard             TEXT    NOT NULL,
    report            TEXT    NOT NULL,
    PRIMARY KEY (drone_id, flight_id)
);
CREATE INDEX flights_by_end ON flights (ended_unix_ms);
CREATE INDEX flights_by_route_end ON flights (route, ended_unix_ms);

-- Each ended flight's flown path, zlib-compressed little-endian f64 triples [x, y, t].
CREATE TABLE flight_paths (
    drone_id      TEXT    NOT NULL,
    flight_id     TEXT    NOT NULL,
    ended_unix_ms BIGINT  NOT NULL,
    points        BIGINT  NOT NULL,
    path          BYTEA    NOT NULL,
    PRIMARY KEY (drone_id, flight_id)
);
CREATE INDEX flight_paths_by_end ON flight_paths (ended_unix_ms);

-- Flights in progress, checkpointed: the figures so far and the path in chunks.
CREATE TABLE in_progress (
    drone_id      TEXT    NOT NULL,
    flight_id     TEXT    NOT NULL,
    shard         TEXT    NOT NULL,
    saved_unix_ms BIGINT  NOT NULL,
    report        TEXT    NOT NULL,
    PRIMARY KEY (drone_id, flight_id)
);
CREATE TABLE in_progress_paths (
    drone_id   TEXT    NOT NULL,
    flight_id  TEXT    NOT NULL,
    first      BIGINT  NOT NULL,
    points     BIGINT  NOT NULL,
    path       BYTEA    NOT NULL,
    PRIMARY KEY (drone_id, flight_id, first)
);

-- Per shard: the service's counters (refused, dropped, throttled), the rollout states.
CREATE TABLE service_state (
    shard TEXT NOT NULL PRIMARY KEY,
    state TEXT NOT NULL
);
