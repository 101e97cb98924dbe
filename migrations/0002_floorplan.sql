-- The facility's floor plan image, uploaded through `PUT /api/v1/floorplan`, so that it
-- survives restarts. At most one row (`id` is always 1): a new upload replaces the old one.
-- `image` is the file as uploaded (PNG, JPEG or SVG, at most the server's size limit);
-- `content_type` its media type as sniffed and checked by the server; `xmin .. ymax` the
-- rectangle of the facility frame, in metres, that the image covers (its left edge at xmin,
-- its bottom edge at ymin); `updated_t` the upload's time, Unix seconds.
CREATE TABLE floorplan (
    id           INTEGER PRIMARY KEY NOT NULL CHECK (id = 1),
    content_type TEXT NOT NULL,
    image        BLOB NOT NULL,
    xmin         REAL NOT NULL,
    ymin         REAL NOT NULL,
    xmax         REAL NOT NULL,
    ymax         REAL NOT NULL,
    updated_t    REAL NOT NULL
);
