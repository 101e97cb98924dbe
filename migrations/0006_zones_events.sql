-- Zones (issue 14): one row per zone, its whole definition as JSON (belfry_proto::api::Zone).
-- Seeded from the facility file's [[zones]] on the first start (recorded in `meta` as
-- `zones_seeded`); after that the database wins, so the zones API's changes survive restarts.
CREATE TABLE zones (
    id        TEXT PRIMARY KEY NOT NULL,
    body      TEXT NOT NULL,
    updated_t REAL NOT NULL
);

-- Events (enter, exit, dwell, lost, found, ...), derived from the estimates by each pipeline
-- worker's zone engine and written by the store writer in the same transaction as the
-- positions of the same batch. `id` orders them (and is the paging cursor); `body` is the
-- event's JSON (belfry_proto::api::Event); the columns are what queries filter on.
CREATE TABLE events (
    id   INTEGER PRIMARY KEY AUTOINCREMENT,
    t    REAL NOT NULL,
    kind TEXT NOT NULL,
    tag  TEXT,
    zone TEXT,
    body TEXT NOT NULL
);
CREATE INDEX events_t ON events (t);
CREATE INDEX events_tag_t ON events (tag, t);
CREATE INDEX events_zone_t ON events (zone, t);
