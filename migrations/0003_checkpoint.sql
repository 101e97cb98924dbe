-- The last checkpoint of the live state that is not in the other tables: what lets a
-- restarted (or crashed) server continue exactly where it was instead of starting over.
-- Written by the store writer in the same transaction as the positions derived before it,
-- so the checkpoint never claims more than is stored.
--
-- `journal_seq`: every frame-journal record with a smaller sequence number is reflected in
-- the state below (and its positions are stored); at start the server re-processes the
-- records from here on. `ingest` is JSON: each gateway's receive window (session, cumulative
-- and selective acks), so replayed datagrams of an older session or an already seen
-- sequence number are refused after a restart. `t` is when it was taken, Unix seconds.
-- At most one row (`id` is always 1).
CREATE TABLE checkpoint (
    id          INTEGER PRIMARY KEY NOT NULL CHECK (id = 1),
    number      INTEGER NOT NULL,
    journal_seq INTEGER NOT NULL,
    t           REAL NOT NULL,
    ingest      TEXT NOT NULL
);

-- The trackers' state at the checkpoint, one row per pipeline worker of the server that
-- took it (the next start may have another number of workers: it re-distributes the tags).
-- `state` is JSON: the anchors the state refers to and each tag's filter, reorder buffer,
-- open epoch, NLOS memory and counters (belfry_core::tracker::TrackerSetSnapshot).
CREATE TABLE checkpoint_trackers (
    shard INTEGER PRIMARY KEY NOT NULL,
    state TEXT NOT NULL
);
