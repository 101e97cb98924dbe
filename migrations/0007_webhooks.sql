-- Webhook delivery (issue 14): the `events` table is the outbox, so a webhook needs only a
-- cursor into it, one row per `[[webhooks]] id`. The delivery task sends the events after
-- `last_event_id` that pass the webhook's filter, in id order, and moves the cursor past an
-- event only after the receiver answered 2xx (or past events its filter does not take), so
-- an event is never skipped because a receiver was down, and a restart resends at most the
-- event that was in flight.
--
-- A webhook id seen for the first time starts at the last event stored then (no flood of
-- history); a row whose id left the facility file is kept, so the id coming back resumes.
CREATE TABLE webhook_cursors (
    webhook         TEXT PRIMARY KEY NOT NULL,
    -- events.id of the last event delivered or passed over (0: none yet).
    last_event_id   INTEGER NOT NULL,
    -- Events delivered (2xx) through this cursor, all time.
    delivered       INTEGER NOT NULL DEFAULT 0,
    -- Failed attempts at the event after the cursor, in a row (0 once one succeeds).
    attempts        INTEGER NOT NULL DEFAULT 0,
    -- HTTP status of the last answer (NULL: none yet, or no answer: refused, timed out).
    last_status     INTEGER,
    -- Why the last attempt failed (NULL after a success).
    last_error      TEXT,
    -- Unix seconds of the last attempt, and of the last success.
    last_attempt_t  REAL,
    last_success_t  REAL,
    -- Unix seconds this row was created.
    created_t       REAL NOT NULL
);
