-- skylane flight history, schema version 1 (SQLite). The same tables as
-- ../postgres/0001_flight_history.sql; docs/flight-history.md describes every column.

-- Every ended flight: one row, its figures as the ground judged them.
CREATE TABLE flights (
    drone_id          TEXT    NOT NULL,
    flight_id         TEXT    NOT NULL,
    route             TEXT    NOT NULL,
    route_known       INTEGER NOT NULL,
    model_version     INTEGER,
    model_sha256      TEXT,
    started_unix_ms   INTEGER NOT NULL,
    ended_unix_ms     INTEGER NOT NULL,
    outcome           TEXT    NOT NULL,
    outcome_detail    TEXT,
    drone_outcome     TEXT,
    mwmd_m            REAL,
    mctd_m            REAL,
    xtd_m             REAL,
    max_cross_track_m REAL,
    waypoints_passed  INTEGER,
    samples           INTEGER NOT NULL,
    missing           INTEGER NOT NULL,
    late              INTEGER NOT NULL,
    duplicates        INTEGER NOT NULL,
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
    ended_unix_ms INTEGER NOT NULL,
    points        INTEGER NOT NULL,
    path          BLOB    NOT NULL,
    PRIMARY KEY (drone_id, flight_id)
);
CREATE INDEX flight_paths_by_end ON flight_paths (ended_unix_ms);

-- Flights in progress, checkpointed: the figures so far and the path in chunks.
CREATE TABLE in_progress (
    drone_id      TEXT    NOT NULL,
    flight_id     TEXT    NOT NULL,
    shard         TEXT    NOT NULL,
    saved_unix_ms INTEGER NOT NULL,
    report        TEXT    NOT NULL,
    PRIMARY KEY (drone_id, flight_id)
);
CREATE TABLE in_progress_paths (
    drone_id   TEXT    NOT NULL,
    flight_id  TEXT    NOT NULL,
    first      INTEGER NOT NULL,
    points     INTEGER NOT NULL,
    path       BLOB    NOT NULL,
    PRIMARY KEY (drone_id, flight_id, first)
);

-- Per shard: the service's counters (refused, dropped, throttled), the rollout states.
CREATE TABLE service_state (
    shard TEXT NOT NULL PRIMARY KEY,
    state TEXT NOT NULL
);
