-- The tag registry (issue 14): what the facility says about a tag ("this is forklift 3"), set
-- through `PUT /api/v1/tags/{id}/info` or a bulk import (`POST /api/v1/registry`, `belfry tags
-- import`). One row per registered tag. A tag needs no row to be tracked, and a row needs no
-- tag ever seen: there is no foreign key to `tags`.
--
-- `id` is the tag id; `name`, `kind`, `group_name` (`group` is an SQL keyword) and `colour`
-- are NULL when not set; `metadata` is a JSON object as compact text ('{}' when empty);
-- `updated_t` is the time of the last create or replace, Unix seconds.
--
-- The server validates every entry before it writes it (`TagInfo::validate` in
-- belfry_proto::api::registry); the CHECKs below repeat the rules SQL can say, so that no
-- writer (a bug, an operator's `sqlite3` shell) can store an entry the API would refuse, and
-- so that a bad row fails the whole import it is part of.
CREATE TABLE tag_info (
    id         TEXT PRIMARY KEY NOT NULL CHECK (length(id) BETWEEN 1 AND 64),
    name       TEXT CHECK (name IS NULL OR length(name) BETWEEN 1 AND 128),
    kind       TEXT CHECK (kind IS NULL OR (length(kind) BETWEEN 1 AND 64
                   AND kind NOT GLOB '*[^A-Za-z0-9._:-]*')),
    group_name TEXT CHECK (group_name IS NULL OR (length(group_name) BETWEEN 1 AND 64
                   AND group_name NOT GLOB '*[^A-Za-z0-9._:-]*')),
    colour     TEXT CHECK (colour IS NULL OR (length(colour) = 7
                   AND colour GLOB '#[0-9A-Fa-f][0-9A-Fa-f][0-9A-Fa-f][0-9A-Fa-f][0-9A-Fa-f][0-9A-Fa-f]')),
    metadata   TEXT NOT NULL DEFAULT '{}' CHECK (json_valid(metadata)
                   AND json_type(metadata) = 'object' AND length(CAST(metadata AS BLOB)) <= 16384),
    updated_t  REAL NOT NULL
) WITHOUT ROWID;
