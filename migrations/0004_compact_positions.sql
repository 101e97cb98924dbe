-- Compact track rows (issue 12, item 7): still one row per estimate, clustered per tag, but
-- keyed on a small tag number instead of the tag's id, with the per-range JSON and the rarely
-- present fields packed into one binary `extra` value and the status stored as a small code.
-- A 2-D row with its covariance and without ranges goes from 91 to 77 bytes on disk, B-tree
-- included; with four ranges from 317 to 136 (3,000,000 rows of 5,000 tags, measured side by
-- side in docs/performance.md, "Store layout").
--
-- Why still WITHOUT ROWID, clustered on (tag, t): a tag's track stays one contiguous range of
-- the key (the fastest read), and appending rows of thousands of interleaved tags dirties one
-- leaf per tag per commit in this layout and in a rowid table with a (tag, t) index alike (the
-- index is clustered by tag too), but the rowid table writes every row twice and reads a
-- track row by row from all over the file. What made writes slow was the row size (a
-- 311-byte row filled a leaf every 13 rows, so nearly every commit split a leaf of every tag)
-- and the write connection's settings (see server/src/store/mod.rs, `writer_options`).
-- Measured beside this layout, the rowid table writes faster while its index is small and
-- about as fast once it is not, and takes 94 bytes a 2-D row.
--
-- `tags` gets `num`, an INTEGER PRIMARY KEY (an alias of the rowid, so VACUUM keeps it): the
-- number `positions` is keyed on. One to three bytes a row instead of the id (up to 64 bytes,
-- repeated in every row and again in the B-tree's interior pages). Numbers are given in id
-- order to the tags already known here and in arrival order to new ones.
--
-- Columns of `positions`:
-- - `x .. cov_zz` stay REAL: SQLite writes a REAL column whose value is integral as an
--   integer, 0 and 1 in no bytes at all (the unused covariance terms of a 2-D tag, a tag
--   height of 1.0), so a column costs one header byte more than a packed blob would, and
--   positions stay readable with plain SQL. Unknown (NaN) values are NULL, as before.
-- - `status`: 0 ok, 1 dead_reckoning, 2 degraded, 3 lost (0 and 1 take no bytes at all).
-- - `extra`: NULL when the estimate has no velocity, no scale factor, no ranges and is not a
--   snapshot; otherwise a BLOB whose first byte is its format (0x01). Format 0x01, written and
--   read by server/src/store/positions.rs (`encode_extra`, `decode_extra`), all numbers
--   little-endian IEEE 754 binary64, every length checked before use:
--     u8 flags: bit 0 velocity, bit 1 scale factor, bit 2 snapshot; other bits 0
--     [3 x f64 velocity, m/s] [f64 scale factor]
--     varint (LEB128, at most 10 bytes) number of ranges, then per range:
--       u8 anchor id length (1-64), the id's bytes (ASCII)
--       u8 flags: bits 0-1 fate (0 used, 1 replaced_nlos, 2 gated), bit 2 used_m is a
--       separate value (else it is bit for bit measured_m), bit 3 NLOS probability present;
--       other bits 0
--       f64 measured_m [f64 used_m] [f64 nlos_probability]
--
-- Rows in the old layout are moved here by the server at its first start on this schema, not
-- by this file: the binary floats of `extra` are beyond SQL. This migration keeps them in
-- `positions_0001` (the old table, renamed); `Store::open` converts them in key order in
-- batches, each batch one transaction that inserts the converted rows here and deletes them
-- there (a crash resumes where it stopped and no row is ever in both or neither), then drops
-- `positions_0001`. See server/src/store/positions.rs, `convert_legacy_positions`.
--
-- Space freed by retention goes back to the OS only with `auto_vacuum = INCREMENTAL`. A new
-- file is created that way (a connection setting, see server/src/store/mod.rs); an existing
-- file takes a VACUUM. sqlx 0.8 runs every SQLite migration in a transaction (its
-- `-- no-transaction` marker is honoured for PostgreSQL only) and VACUUM cannot run in one,
-- so `Store::open` switches the mode once, after the conversion (which leaves the old table's
-- pages free for the VACUUM to drop); see server/src/store/retention.rs.

CREATE TABLE tags_0004 (
    num          INTEGER PRIMARY KEY NOT NULL,
    id           TEXT NOT NULL,
    first_seen_t REAL NOT NULL,
    last_seen_t  REAL NOT NULL,
    x            REAL,
    y            REAL,
    z            REAL,
    status       TEXT NOT NULL
);
INSERT INTO tags_0004 (id, first_seen_t, last_seen_t, x, y, z, status)
    SELECT id, first_seen_t, last_seen_t, x, y, z, status FROM tags ORDER BY id;
DROP TABLE tags;
ALTER TABLE tags_0004 RENAME TO tags;
CREATE UNIQUE INDEX tags_by_id ON tags (id);

ALTER TABLE positions RENAME TO positions_0001;

-- Every tag with rows has a row in `tags` (written in the same transaction); this only
-- guards the conversion against a file another program wrote positions into.
INSERT INTO tags (id, first_seen_t, last_seen_t, status)
    SELECT tag, min(t), max(t), 'lost' FROM positions_0001
    WHERE tag NOT IN (SELECT id FROM tags) GROUP BY tag ORDER BY tag;

CREATE TABLE positions (
    tag_num INTEGER NOT NULL,
    t       REAL NOT NULL,
    x       REAL,
    y       REAL,
    z       REAL,
    cov_xx  REAL,
    cov_xy  REAL,
    cov_xz  REAL,
    cov_yy  REAL,
    cov_yz  REAL,
    cov_zz  REAL,
    status  INTEGER NOT NULL,
    extra   BLOB,
    PRIMARY KEY (tag_num, t)
) WITHOUT ROWID;

-- The track rows with the tag's id and the status's name, for people and scripts reading
-- the file with plain SQL (`SELECT * FROM tag_positions WHERE tag = 'R1' ORDER BY t` is a
-- search of both keys). The server reads `positions` itself.
CREATE VIEW tag_positions AS
    SELECT tags.id AS tag, p.t, p.x, p.y, p.z, p.cov_xx, p.cov_xy, p.cov_xz, p.cov_yy,
           p.cov_yz, p.cov_zz,
           CASE p.status WHEN 0 THEN 'ok' WHEN 1 THEN 'dead_reckoning' WHEN 2 THEN 'degraded'
                         WHEN 3 THEN 'lost' ELSE p.status END AS status,
           p.extra
    FROM tags JOIN positions p ON p.tag_num = tags.num;
