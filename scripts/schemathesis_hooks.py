"""Schemathesis hooks for Belfry's API (loaded by scripts/schemathesis.sh).

The OpenAPI document states every rule of a single value (types, ranges, patterns, enums).
A few rules relate two values, which JSON Schema cannot state; the document says them in
words, the server answers 400, and Schemathesis would otherwise call that a schema-valid
request refused. These hooks make Schemathesis's *positive* cases (the ones it claims are
valid) obey those rules too, so that the check that valid data is accepted stays on for
every operation. Negative cases are left alone: they are meant to be refused.

The rules (docs/api.md has them for people):
- PUT /api/v1/anchors/{id}: the body's `id` is the path's.
- GET /api/v1/tags/{id}/track: `from <= to` (`from` defaults to 0); times in any of the
  `Time` forms (`-15m`, RFC 3339, ...), compared as the server resolves them.
- GET /api/v1/geometry/grid: `bounds` ordered (`xmin <= xmax`, `ymin <= ymax`); at most
  40,000 grid points.
- PUT /api/v1/floorplan: `bounds` with `xmin < xmax` and `ymin < ymax`; the body is an
  image of its declared type (by its content, which a schema cannot say).
- PUT /api/v1/tags/{id}/info and POST /api/v1/registry: `metadata` at most 16 KiB as compact
  JSON (a size in bytes, which JSON Schema cannot say); in an import each tag at most once.
- PUT /api/v1/zones/{id}: the body's `id`, when present, is the path's; the polygon is simple
  (no edge crossing another) with an area of at least 0.01 m^2; `z_min_m <= z_max_m`.
- GET /api/v1/events: `from <= to` (`from` defaults to 0).
- GET /api/v1/reports/zone-time: `from <= to` (`to` defaults to now, `from` to `to` - 24 h).

Where a case cannot be made to obey a rule (an image's content, the layout of the moment),
`filter_failure` drops exactly that documented refusal (STATE_DEPENDENT) and nothing else.
"""

import json
import re
import time

import schemathesis

# The smallest SVG the server takes as one (it checks the content: an `<svg` root element).
# Schemathesis validates a case again after a hook changed it, and takes bytes for invalid
# there, so only a text body can be made valid this way: PNG and JPEG bodies stay as
# generated, and their refusal is one of STATE_DEPENDENT's content rules below.
SVG = '<svg xmlns="http://www.w3.org/2000/svg" width="9" height="9"/>'

# The server's grid limit (server/src/http/geometry.rs, MAX_API_GRID_POINTS).
MAX_GRID_POINTS = 40_000

# The registry's metadata limit, bytes of compact JSON (belfry_proto::api::registry,
# MAX_TAG_METADATA_BYTES).
MAX_METADATA_BYTES = 16 * 1024


def _small_metadata(entry):
    """A registry entry (or import row) whose `metadata` fits the server's size limit: an
    oversized one (measured as the server does, compact UTF-8 JSON) is emptied."""
    if not isinstance(entry, dict) or not isinstance(entry.get("metadata"), dict):
        return entry
    text = json.dumps(entry["metadata"], separators=(",", ":"), ensure_ascii=False)
    if len(text.encode("utf-8", "surrogatepass")) > MAX_METADATA_BYTES:
        return {**entry, "metadata": {}}
    return entry


def _positive(case):
    """Whether the case and each of its parts (path, query, body) are meant to be valid: a
    case of the coverage phase may be negative in its body alone."""
    meta = case.meta
    return (
        meta is not None
        and meta.generation.mode.is_positive
        and all(c.mode.is_positive for c in meta.components.values())
    )


def _number(value):
    """A query value as a number (the coverage phase hands them over as text), else None."""
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return None
    return None


def _ordered(text, strict):
    """`bounds` text with each axis's two numbers in order (their own spelling kept, since
    the pattern bounds the spelling); None when a strict rectangle cannot be had by swapping."""
    parts = text.split(",")
    if len(parts) != 4:
        return text
    try:
        xmin, ymin, xmax, ymax = (float(p) for p in parts)
    except ValueError:
        return text
    if xmin > xmax:
        parts[0], parts[2] = parts[2], parts[0]
    if ymin > ymax:
        parts[1], parts[3] = parts[3], parts[1]
    if strict and (xmin == xmax or ymin == ymax):
        return None
    return ",".join(parts)


# A simple polygon (a 4 m x 3 m rectangle), for a generated one that is not: a random list
# of points is almost never a simple polygon, which only geometry can say.
SQUARE = [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]]


def _days_from_civil(y, m, d):
    """Days from 1970-01-01 (H. Hinnant's algorithm, as belfry_proto::time)."""
    y -= m <= 2
    era = y // 400
    yoe = y - era * 400
    doy = (153 * (m + (-3 if m > 2 else 9)) + 2) // 5 + d - 1
    doe = yoe * 365 + yoe // 4 - yoe // 100 + doy
    return era * 146097 + doe - 719468


_CALENDAR = re.compile(
    r"(\d{4})-(\d{2})-(\d{2})"
    r"(?:T(\d{2}):(\d{2}):(\d{2})(\.\d+)?(?:Z|([+-])(\d{2}):(\d{2})))?"
)
_SPAN = re.compile(r"-(\d*\.?\d*)([smhdw])")
_UNITS = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 604800}


def _time(value, now):
    """A time parameter (the `Time` schema: Unix seconds, RFC 3339, a date, now, today,
    yesterday, -15m) as Unix seconds against `now`, as the server resolves it; None when it
    is none of these (the server refuses it anyway)."""
    number = _number(value)
    if number is not None or not isinstance(value, str):
        return number
    text = value.strip(" ")
    if text == "now":
        return now
    if text in ("today", "yesterday"):
        return (now // 86400 - (text == "yesterday")) * 86400
    m = _SPAN.fullmatch(text)
    if m:
        try:
            return now - float(m.group(1)) * _UNITS[m.group(2)]
        except ValueError:
            return None
    m = _CALENDAR.fullmatch(text)
    if m:
        y, mo, d = (int(g) for g in m.group(1, 2, 3))
        t = _days_from_civil(y, mo, d) * 86400
        if m.group(4):
            t += int(m.group(4)) * 3600 + int(m.group(5)) * 60 + int(m.group(6))
            t += float(m.group(7)) if m.group(7) else 0.0
            if m.group(8):
                offset = int(m.group(9)) * 3600 + int(m.group(10)) * 60
                t -= offset if m.group(8) == "+" else -offset
        return float(t)
    return None


def _ordered_from_to(q):
    """A query with `from <= to` (`from` defaulting to 0), by swapping."""
    now = time.time()
    lo, hi = _time(q.get("from"), now), _time(q.get("to"), now)
    if hi is not None:
        if lo is not None:
            if lo > hi:
                return {**q, "from": q["to"], "to": q["from"]}
        elif "from" not in q and hi < 0:
            return {**q, "from": q["to"]}
    return q


@schemathesis.hook
def before_call(context, case, kwargs):
    """Makes a valid case obey the rules that relate two values, right before it is sent:
    after the stateful phase has filled in values from earlier responses (a path id from
    `GET /api/v1/anchors`), which a `map_case` hook would not see."""
    if not _positive(case):
        return
    label = f"{case.operation.method.upper()} {case.operation.path}"
    if label == "PUT /api/v1/anchors/{id}":
        body, path = case.body, case.path_parameters or {}
        if isinstance(body, dict) and isinstance(path.get("id"), str):
            case.body = {**body, "id": path["id"]}
    elif label in ("GET /api/v1/tags/{id}/track", "GET /api/v1/events"):
        case.query = _ordered_from_to(case.query or {})
    elif label == "GET /api/v1/reports/zone-time":
        q = dict(case.query or {})
        now = time.time()
        lo, hi = _time(q.get("from"), now), _time(q.get("to"), now)
        if lo is not None and hi is not None and lo > hi:
            q["from"], q["to"] = q["to"], q["from"]
        elif lo is not None and hi is None:
            # `to` defaults to now: a `from` in the future needs its own `to`.
            q["to"] = q["from"]
        case.query = q
    elif label == "PUT /api/v1/zones/{id}":
        body, path = case.body, case.path_parameters or {}
        if isinstance(body, dict):
            body = {**body, "polygon": SQUARE}
            if "id" in body and isinstance(path.get("id"), str):
                body["id"] = path["id"]
            lo, hi = body.get("z_min_m"), body.get("z_max_m")
            if _number(lo) is not None and _number(hi) is not None and lo > hi:
                body["z_min_m"], body["z_max_m"] = hi, lo
            case.body = body
    elif label == "GET /api/v1/geometry/grid":
        q = dict(case.query or {})
        bounds = q.get("bounds")
        if isinstance(bounds, str):
            q["bounds"] = _ordered(bounds, strict=False)
            try:
                xmin, ymin, xmax, ymax = (float(p) for p in q["bounds"].split(","))
                step = _number(q.get("step", 0.5))
            except ValueError:
                xmin = None
            if xmin is not None and step is not None and step > 0:
                points = ((xmax - xmin) / step + 1) * ((ymax - ymin) / step + 1)
                if points > MAX_GRID_POINTS:
                    # The smallest step that fits, with room for rounding.
                    side = max(xmax - xmin, ymax - ymin)
                    q["step"] = side / (MAX_GRID_POINTS**0.5 - 2) * 1.01
        case.query = q
    elif label == "PUT /api/v1/tags/{id}/info":
        case.body = _small_metadata(case.body)
    elif label == "POST /api/v1/registry":
        if isinstance(case.body, list):
            seen, rows = set(), []
            for row in case.body:
                key = row.get("id") if isinstance(row, dict) else None
                if isinstance(key, str):
                    if key in seen:
                        continue
                    seen.add(key)
                rows.append(_small_metadata(row))
            case.body = rows
    elif label == "PUT /api/v1/floorplan":
        if (case.media_type or "").split(";")[0].strip() == "image/svg+xml":
            case.body = SVG
        q = dict(case.query or {})
        if isinstance(q.get("bounds"), str):
            q["bounds"] = _ordered(q["bounds"], strict=True) or "0,0,9,9"
        case.query = q


# Documented refusals of schema-valid requests that no generated case can foresee:
# (operation, status, what the error says).
STATE_DEPENDENT = [
    # An image's content: no schema can say "a PNG" (the body is `format: binary`).
    ("PUT /api/v1/floorplan", 400, b"the floor plan image is empty"),
    ("PUT /api/v1/floorplan", 400, b"is not a PNG, JPEG or SVG image (by its content)"),
    ("PUT /api/v1/floorplan", 400, b"but was declared as"),
    # Without `bounds`, the grid covers the anchors' bounding box, which the run itself
    # changes (it puts anchors anywhere within +-1e6 m).
    ("GET /api/v1/geometry/grid", 400, b"the grid would exceed"),
    # A 422 of the geometry is the layout's, never the request's: the geometry is singular
    # at the point (far away from every anchor, or on one), or the run has deleted all
    # anchors but one or two.
    ("GET /api/v1/geometry", 422, b""),
    ("GET /api/v1/geometry/grid", 422, b""),
    # A body over the documented 8 MiB is a 413 whatever else it breaks (a negative case of
    # more than 10,000 rows with large metadata is both): a size in bytes, which no schema
    # says, and 413 is not among the refusals Schemathesis expects.
    ("POST /api/v1/registry", 413, b"the body is over 8 MiB"),
]


@schemathesis.hook
def filter_failure(context, failure, case, response):
    """Keeps every failure but the documented refusals of STATE_DEPENDENT."""
    if response is None:
        return True
    label = f"{case.operation.method.upper()} {case.operation.path}"
    return not any(
        label == op and response.status_code == status and what in response.content
        for op, status, what in STATE_DEPENDENT
    )
