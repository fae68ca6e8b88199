-- skylane flight history, schema version 2 (PostgreSQL): the flight logs drones uploaded.
-- The same table as ../sqlite/0002_flight_logs.sql; docs/flight-history.md describes it.

-- A flight's uploaded log (MCAP), verified: the file in the telemetry state folder
-- (relative to it), its size and sha256. One per flight; a flight's row in `flights`
-- names the same drone_id and flight_id.
CREATE TABLE flight_logs (
    drone_id         TEXT   NOT NULL,
    flight_id        TEXT   NOT NULL,
    file             TEXT   NOT NULL,
    bytes            BIGINT NOT NULL,
    sha256           TEXT   NOT NULL,
    uploaded_unix_ms BIGINT NOT NULL,
    PRIMARY KEY (drone_id, flight_id)
);
