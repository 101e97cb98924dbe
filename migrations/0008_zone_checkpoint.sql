-- The zone engines' state in the checkpoint, and events stored once.
--
-- `zones`: each worker's zone engine state at the checkpoint (JSON,
-- belfry_core::zones::EngineState: per tag its visits, entry times and dwell flags), so a
-- restarted server neither enters again the zones its tags were already in nor forgets to
-- exit them. NULL in a checkpoint taken before this migration: those tags' visits start
-- afresh.
ALTER TABLE checkpoint_trackers ADD COLUMN zones TEXT;

-- After a crash the server re-processes the frame journal after the last checkpoint; its
-- estimates are replaced in place (positions are keyed by tag and time), and the events they
-- derive again are the same: this key lets the writer's `INSERT OR IGNORE` keep the first.
-- Gateway and anchor events have neither tag nor zone: their id (in the body) is part of the
-- key, so two gateways going down at the same instant are two events.
CREATE UNIQUE INDEX events_once ON events (
    t, kind, IFNULL(tag, ''), IFNULL(zone, ''),
    IFNULL(json_extract(body, '$.gateway'), ''), IFNULL(json_extract(body, '$.anchor'), '')
);
