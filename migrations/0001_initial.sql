-- Belfry initial schema.
--
-- Times are Unix seconds (REAL), lengths metres, variances m^2, as everywhere in Belfry.
-- Numeric columns other than keys are nullable on purpose: SQLite stores a NaN bound as a
-- REAL as NULL, and one non-finite value must not fail a whole batch of the writer (the
-- store reads NULL back as NaN).

-- Small key/value facts about this database, e.g. whether the anchors were seeded from the
-- facility file ('anchors_seeded'), so that "no anchors" after an API delete is told apart
-- from a first start.
CREATE TABLE meta (
    key   TEXT PRIMARY KEY NOT NULL,
    value TEXT NOT NULL
);

-- The anchor layout. `config_json` is the full AnchorConfig (the facility file's
-- [[anchors]] entry as JSON) and is what the server loads; id, position and ranging are
-- copies for humans and SQL queries.
CREATE TABLE anchors (
    id          TEXT PRIMARY KEY NOT NULL,
    x           REAL NOT NULL,
    y           REAL NOT NULL,
    z           REAL NOT NULL,
    ranging     TEXT NOT NULL,
    config_json TEXT NOT NULL,
    updated_t   REAL NOT NULL
);

-- One row per tag ever seen: bookkeeping and the last position. Upserted once per tag per
-- write batch, in the same transaction as that batch's positions, so every tag that has
-- rows in `positions` has a row here (retention relies on that).
CREATE TABLE tags (
    id           TEXT PRIMARY KEY NOT NULL,
    first_seen_t REAL NOT NULL,
    last_seen_t  REAL NOT NULL,
    x            REAL,
    y            REAL,
    z            REAL,
    status       TEXT NOT NULL
);

-- One row per gateway: last contact and running totals (the server adds increments).
-- `session` is the gateway's current session as a u64 stored in the i64 bit pattern.
CREATE TABLE gateways (
    id          TEXT PRIMARY KEY NOT NULL,
    last_seen_t REAL NOT NULL,
    datagrams   INTEGER NOT NULL DEFAULT 0,
    frames      INTEGER NOT NULL DEFAULT 0,
    lost        INTEGER NOT NULL DEFAULT 0,
    session     INTEGER NOT NULL DEFAULT 0
);

-- Track rows: one per estimate. WITHOUT ROWID and keyed on (tag, t) so that a tag's track
-- is one contiguous range of the primary key B-tree (measured: 36,000 rows of one tag out
-- of 3.6 M read in 9 ms, against 52 ms for a rowid table with an index on (tag, t)).
-- A second estimate of the same tag at the same t replaces the first (INSERT OR REPLACE):
-- re-processing a period writes over what was stored for it instead of failing.
-- `cov_*` is the upper triangle of the position covariance. `ranges` is compact JSON, one
-- array per range: [anchor, measured_m, used_m, fate]. `vx, vy, vz` are NULL unless the
-- constant-velocity model is used; `snapshot` is 1 for a (re-)acquisition from a fix.
CREATE TABLE positions (
    tag          TEXT NOT NULL,
    t            REAL NOT NULL,
    x            REAL,
    y            REAL,
    z            REAL,
    cov_xx       REAL,
    cov_xy       REAL,
    cov_xz       REAL,
    cov_yy       REAL,
    cov_yz       REAL,
    cov_zz       REAL,
    status       TEXT NOT NULL,
    scale_factor REAL,
    vx           REAL,
    vy           REAL,
    vz           REAL,
    snapshot     INTEGER NOT NULL DEFAULT 0,
    ranges       TEXT NOT NULL,
    PRIMARY KEY (tag, t)
) WITHOUT ROWID;

-- Raw frames, written only with `store_frames = true`, so that a period can be
-- re-processed with other settings. Keyed on t first: frames are read back by period (all
-- tags, in t order, as a tracker consumes them) and deleted by age, both range scans of
-- the key; inserts arrive in roughly increasing t and append at the B-tree's end.
-- (tag, kind, anchor) make the key unique per measurement; `anchor` is '' for odometry.
-- A duplicate frame replaces the stored one. `frame_json` is the fixed JSON form.
CREATE TABLE frames (
    t          REAL NOT NULL,
    tag        TEXT NOT NULL,
    kind       TEXT NOT NULL,
    anchor     TEXT NOT NULL,
    frame_json TEXT NOT NULL,
    PRIMARY KEY (t, tag, kind, anchor)
) WITHOUT ROWID;
