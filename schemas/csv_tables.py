"""Observation tables as CSV: a ``multipart/form-data`` session upload and its JSON equivalent.

Pure helpers (no I/O, no database): the API calls :func:`compose_session` on arrival and the
worker calls it again on the verbatim stored body, so both see the same dict, which is then
validated by the same pydantic models as a JSON upload (``schemas.sessions.SessionUpload``).

The request
-----------
``POST /v1/sessions`` with ``Content-Type: multipart/form-data; boundary=...`` (the boundary
is required, 1-70 characters, RFC 2046; the whole header at most 100 characters, as it is
stored). The body starts with the first boundary line (no preamble) and ends with the closing
boundary (``--boundary--``; anything after it is ignored). Every part needs
``Content-Disposition: form-data; name="..."``; the ``filename`` is ignored.
``Content-Transfer-Encoding``, if given, must be 7bit, 8bit or binary. At most
:data:`MAX_PARTS` parts, each name at most once:

* ``session`` (required): the normal JSON envelope, UTF-8, media type ``application/json``
  (or no ``Content-Type``). The table fields a CSV part fills may be omitted from it.
* one part per table, named after the table (see :data:`TABLES`), media type ``text/csv``,
  ``text/plain``, ``application/vnd.ms-excel``, ``application/octet-stream`` or none; a
  ``charset`` other than utf-8 / us-ascii is refused:

  ========================== ============ =================================================
  kind                       part         fills
  ========================== ============ =================================================
  multilateration.selfcal    ``lengths``  ``data.lengths`` (required here or in the JSON)
  multilateration.selfcal    ``absolute`` ``data.absolute`` (optional)
  multilateration.measure    ``lengths``  ``data.lengths``
  wmps.orientation / measure ``angles``   ``data.receivers[].angles``
  ========================== ============ =================================================

  A table given both in the JSON and as a part is refused (``duplicate_table``). Other
  kinds (``multilateration.plan``) take no tables. Numbers are in the session's ``units``,
  exactly as in JSON.

The CSV dialect
---------------
* UTF-8, an optional byte-order mark at the start; line ends LF, CRLF or CR.
* A line that is empty or whose first non-blank character is ``#`` is a comment (ignored;
  comments are whole lines only). Rows are numbered by physical line in the file, 1-based,
  comments included, so ``row 7`` is what an editor shows as line 7.
* Comma-separated; fields may be double-quoted (``""`` inside quotes is a quote) but may
  not span lines. Spaces and tabs around every field are ignored. Every row has as many
  fields as the header (``ragged_row`` otherwise; a trailing comma is one more field).
* A reading is empty (missing reading -> null, never zero) or a decimal number with ``.`` as
  decimal point: ``[+-]digits[.digits][e[+-]digits]`` (``.5`` and ``5.`` too). No thousands
  separators, underscores, hex or decimal commas (``not_a_number``); ``nan``, ``inf``,
  ``infinity`` and values that overflow a double are ``non_finite``.

Lengths (``lengths``, ``absolute``): the header is ``target`` followed by one column per
station, named by station id, in any order; they are mapped by id onto the JSON's station
order (``data.stations[].id`` for selfcal, ``data.station_ids`` for measure). A column that is
no station is ``unknown_station``, a station without a column ``missing_column``, a repeated
column ``duplicate_column``. One row per target, in file order; the ``target`` field is a
label (required, unique within the file) that names the row in messages and is not part of the
composed session (give ``point_ids`` in the JSON if results must carry ids). When both
``lengths`` and ``absolute`` come as CSV, their target labels must agree row by row.

Angles (``angles``): the header is ``receiver_id`` followed by ``<transmitter_id>.0`` and
``<transmitter_id>.1`` (plane 0 and 1; the id is what precedes the last dot) for every
transmitter of the JSON (``data.transmitters[].id`` or ``data.transmitter_ids``), in any order
(``unknown_transmitter``, ``unknown_column`` for another plane suffix, ``missing_column``).
One row per receiver; ``receiver_id`` is the receiver's id (required, unique, an identifier).
The composed ``data.receivers`` follows the row order; a receiver also listed in the JSON
(with e.g. its ``control_point`` but no ``angles``) is merged by id, and one listed in the
JSON without a row is ``missing_row``. Reference receivers' repeated scans stay in the JSON.

Errors
------
:class:`TableError` carries a list of ``{"field", "reason", "message"}`` dicts (the shape
of the API's problem ``errors[]``), at most :data:`MAX_ERRORS` (100), and the count of all
the errors found (``total``: every cell of a table is checked, so ``more_errors`` says how
many were not listed, see :meth:`TableError.problem_errors`). CSV fields are named
``<part>.csv: row 7, column B3`` (a cell), ``<part>.csv: row 7`` (a row),
``<part>.csv: column B3`` (a missing column) or ``<part>.csv`` (the file); multipart-level
fields are ``Content-Type``, ``body``, ``session`` or a part's name. Reasons:
``not_a_number``, ``non_finite``, ``unknown_station``, ``unknown_transmitter``,
``unknown_column``, ``missing_column``, ``duplicate_column``, ``ragged_row``, ``bad_header``,
``wrong_delimiter``, ``missing_header``, ``empty_table``, ``missing_label``,
``duplicate_label``, ``label_mismatch``, ``invalid_id``, ``missing_row``, ``duplicate_table``,
``not_utf8``, ``malformed_csv``, ``unsupported_charset``, ``unsupported_media_type``,
``unsupported_encoding``, ``missing_boundary``, ``malformed_multipart``, ``unknown_part``,
``duplicate_part``, ``missing_part``, ``too_many_parts``, ``json_invalid``, ``too_deep`` /
``too_many_keys`` (the session JSON nested deeper than 64 levels or an object with more
than 256 keys, checked before it is parsed: :func:`schemas.budgets.json_structure_error`),
``too_many_cells`` (a table of more than :data:`schemas.budgets.MAX_CELLS` readings,
refused before its cells are converted). A CSV part has no nesting: lines are split and
fields read one line at a time, whatever the content.

Where the JSON does not say where a table goes (``kind`` unknown, ``data`` or the station /
transmitter / receiver lists missing, malformed or with repeated ids) the table is not
composed and the envelope is passed on as it is, so the models report the JSON's own precise
errors. Idempotent retries must resend the same bytes: the stored SHA-256 is of the body as
received, boundary included.
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header

from schemas.budgets import MAX_CELLS, MAX_ERRORS, json_structure_error, more_errors

MULTIPART = "multipart/form-data"
MAX_PARTS = 16
MAX_BOUNDARY = 70
CSV_MEDIA_TYPES = frozenset({"", "text/csv", "text/plain", "application/vnd.ms-excel",
                             "application/octet-stream"})
JSON_MEDIA_TYPES = frozenset({"", "application/json"})
_CHARSETS = frozenset({"utf-8", "utf8", "us-ascii", "ascii"})
_ENCODINGS = frozenset({"7bit", "8bit", "binary"})

_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NON_FINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_IDENTIFIER = re.compile(r"[A-Za-z0-9_.:\-]{1,64}")


@dataclass(frozen=True)
class TableSpec:
    """Where a CSV part goes: the data field it fills and the JSON list naming its columns."""

    part: str
    target: str  # "lengths" | "absolute" | "receivers" (angles)
    ids_key: str  # data field with the column ids
    ids_attr: str | None  # "id" when ids_key is a list of objects, None for a list of strings
    column_kind: str  # "station" | "transmitter"


TABLES: dict[str, dict[str, TableSpec]] = {
    "multilateration.selfcal": {
        "lengths": TableSpec("lengths", "lengths", "stations", "id", "station"),
        "absolute": TableSpec("absolute", "absolute", "stations", "id", "station"),
    },
    "multilateration.measure": {
        "lengths": TableSpec("lengths", "lengths", "station_ids", None, "station"),
    },
    "multilateration.plan": {},
    "wmps.orientation": {
        "angles": TableSpec("angles", "receivers", "transmitters", "id", "transmitter"),
    },
    "wmps.measure": {
        "angles": TableSpec("angles", "receivers", "transmitter_ids", None, "transmitter"),
    },
}


class TableError(ValueError):
    """An upload whose multipart envelope or CSV tables are invalid (-> 422 problem).

    ``errors``: the first :data:`MAX_ERRORS`; ``total``: how many were found in all."""

    def __init__(self, errors: list[dict[str, str]], total: int | None = None):
        self.errors = errors[:MAX_ERRORS]
        self.total = max(len(errors) if total is None else total, len(self.errors))
        super().__init__("; ".join(f"{e['field']}: {e['message']}" for e in self.errors[:5]))

    def problem_errors(self) -> list[dict[str, str]]:
        """The problem's ``errors[]``: the listed errors, then ``more_errors`` if some were
        not listed."""
        rest = self.total - len(self.errors)
        return [*self.errors, more_errors(rest)] if rest > 0 else list(self.errors)


def _show(text: str, quote: bool = True, limit: int = 40) -> str:
    """A user's string in a message: quoted (repr) and cut at ``limit`` characters, so an
    error list never repeats a long cell or header back at length."""
    short = text if len(text) <= limit else text[:limit] + "..."
    return repr(short) if quote else short


def _error(field_: str, reason: str, message: str) -> TableError:
    return TableError([{"field": field_, "reason": reason, "message": message}])


class _Collector:
    """Gathers errors (the first MAX_ERRORS, and the count of all) so one upload reports
    its bad cells at once without building millions of messages."""

    def __init__(self) -> None:
        self.errors: list[dict[str, str]] = []
        self.total = 0

    def add(self, field_: str, reason: str, message: str) -> None:
        self.total += 1
        if len(self.errors) < MAX_ERRORS:
            self.errors.append({"field": field_, "reason": reason, "message": message})

    def full(self) -> bool:
        """Whether further errors are only counted (their messages need not be built)."""
        return len(self.errors) >= MAX_ERRORS

    def absorb(self, exc: TableError) -> None:
        for e in exc.errors:
            self.add(e["field"], e["reason"], e["message"])
        self.total += exc.total - len(exc.errors)

    def raise_if_any(self) -> None:
        if self.total:
            raise TableError(self.errors, self.total)


# --- multipart -------------------------------------------------------------------------------


@dataclass
class Part:
    """One part of a multipart/form-data body."""

    name: str
    filename: str | None
    media_type: str  # lower-case, without parameters; "" when absent
    params: dict[str, str]
    headers: dict[str, str]
    body: bytes = b""


def is_multipart(content_type: str) -> bool:
    """Whether a Content-Type header value is multipart/form-data."""
    return content_type.split(";", 1)[0].strip().lower() == MULTIPART


def _options(value: str) -> tuple[str, dict[str, str]]:
    media, params = parse_options_header(value)
    return media.decode("latin-1"), {k.decode("latin-1").lower(): v.decode("latin-1")
                                     for k, v in params.items()}


def parse_multipart(body: bytes, content_type: str) -> list[Part]:
    """Split a multipart/form-data ``body`` into its parts (in order), checking the envelope."""
    media, params = _options(content_type)
    if media != MULTIPART:
        raise _error("Content-Type", "unsupported_media_type", f"expected {MULTIPART}")
    boundary = params.get("boundary", "")
    if not 1 <= len(boundary) <= MAX_BOUNDARY:
        raise _error("Content-Type", "missing_boundary",
                     f"multipart/form-data needs a boundary of 1-{MAX_BOUNDARY} characters")

    raw_parts: list[tuple[list[tuple[str, str]], bytearray]] = []
    header_field, header_value = bytearray(), bytearray()
    ended = False

    def on_part_begin() -> None:
        raw_parts.append(([], bytearray()))

    def on_header_field(data: bytes, start: int, end: int) -> None:
        header_field.extend(data[start:end])

    def on_header_value(data: bytes, start: int, end: int) -> None:
        header_value.extend(data[start:end])

    def on_header_end() -> None:
        raw_parts[-1][0].append((header_field.decode("latin-1").strip().lower(),
                                 header_value.decode("latin-1").strip()))
        header_field.clear()
        header_value.clear()

    def on_part_data(data: bytes, start: int, end: int) -> None:
        raw_parts[-1][1].extend(data[start:end])

    def on_end() -> None:
        nonlocal ended
        ended = True

    parser = MultipartParser(boundary.encode("latin-1"), {
        "on_part_begin": on_part_begin, "on_header_field": on_header_field,
        "on_header_value": on_header_value, "on_header_end": on_header_end,
        "on_part_data": on_part_data, "on_end": on_end})
    try:
        parser.write(body)
        parser.finalize()
    except MultipartParseError as exc:
        raise _error("body", "malformed_multipart", f"not a valid multipart body: {exc}") from None
    if not ended:
        raise _error("body", "malformed_multipart",
                     "the body ends before the closing boundary (--boundary--)")
    if len(raw_parts) > MAX_PARTS:
        raise _error("body", "too_many_parts", f"{len(raw_parts)} parts, at most {MAX_PARTS}")

    parts: list[Part] = []
    for k, (header_list, data) in enumerate(raw_parts, start=1):
        headers = dict(header_list)
        disp, dparams = _options(headers.get("content-disposition", ""))
        name = dparams.get("name", "")
        if disp != "form-data" or not name:
            raise _error("body", "malformed_multipart",
                         f"part {k} needs Content-Disposition: form-data; name=\"...\"")
        cte = headers.get("content-transfer-encoding", "binary").lower()
        if cte not in _ENCODINGS:
            raise _error(name, "unsupported_encoding",
                         f"Content-Transfer-Encoding {_show(cte)} is not supported; send the bytes")
        media_type, params = _options(headers.get("content-type", ""))
        parts.append(Part(name=name, filename=dparams.get("filename"), media_type=media_type,
                          params=params, headers=headers, body=bytes(data)))
    return parts


# --- CSV -------------------------------------------------------------------------------------


def _decode(part: Part, label: str) -> str:
    """Part body as text: strict UTF-8 with an optional BOM."""
    charset = part.params.get("charset", "utf-8").lower()
    if charset not in _CHARSETS:
        raise _error(label, "unsupported_charset", f"charset {_show(charset)}; send UTF-8")
    try:
        text = part.body.decode("utf-8")
    except UnicodeDecodeError as exc:
        row = part.body[:exc.start].count(b"\n") + 1
        raise _error(f"{label}: row {row}", "not_utf8",
                     f"byte {exc.start} is not valid UTF-8; save the file as UTF-8") from None
    return text.removeprefix("\ufeff")


def _rows(text: str, label: str, errors: _Collector) -> list[tuple[int, list[str]]]:
    """(line number, stripped fields) of every non-comment line."""
    out = []
    for number, line in enumerate(re.split(r"\r\n|\r|\n", text), start=1):
        stripped = line.strip(" \t")
        if not stripped or stripped.startswith("#"):
            continue
        if '"' not in line:  # same fields as csv.reader gives, much faster
            out.append((number, [f.strip(" \t") for f in line.split(",")]))
            continue
        try:
            fields = next(csv.reader([line], strict=True))
        except csv.Error as exc:
            errors.add(f"{label}: row {number}", "malformed_csv", f"unreadable row: {exc}")
            continue
        out.append((number, [f.strip(" \t") for f in fields]))
    return out


def _number(cell: str) -> float | str | None:
    """A reading: float, None (empty) or the reason it is not one."""
    if cell == "":
        return None
    if _NUMBER.fullmatch(cell):
        value = float(cell)
        return value if math.isfinite(value) else "non_finite"
    return "non_finite" if _NON_FINITE.fullmatch(cell) else "not_a_number"


_REASON_TEXT = {"not_a_number": "is not a number (use '.' as decimal point; leave the cell "
                                "empty for a missing reading)",
                "non_finite": "is not a finite number"}


@dataclass
class _Table:
    """A parsed CSV table: one label and one row of cells (in JSON column order) per row."""

    labels: list[str] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)
    cells: list[list[Any]] = field(default_factory=list)


def _header(rows: list[tuple[int, list[str]]], label: str, first: str) -> tuple[int, list[str]]:
    if not rows:
        raise _error(label, "missing_header", f"no header row (expected '{first},...')")
    number, header = rows[0]
    if len(header) == 1 and ";" in header[0]:
        raise _error(f"{label}: row {number}", "wrong_delimiter",
                     "fields must be separated by ',' (this looks like ';')")
    if header[0] != first:
        raise _error(f"{label}: row {number}, column 1", "bad_header",
                     f"the first column must be named {first!r}, got {_show(header[0])}")
    return number, header


def _parse_table(text: str, label: str, first: str, columns: dict[str, int],
                 describe: Callable[[str], tuple[str, str]], id_column: bool = False) -> _Table:
    """Parse a table whose header is ``first`` then the keys of ``columns`` in any order.

    ``columns`` maps a header name to its position in the composed row; ``describe`` gives
    (reason, message) for an unexpected header name. Other cells are readings; the first
    column is the row's label (an identifier when ``id_column``).
    """
    errors = _Collector()
    rows = _rows(text, label, errors)
    errors.raise_if_any()
    hline, header = _header(rows, label, first)
    positions: list[int] = []
    seen: dict[str, int] = {}
    for k, name in enumerate(header[1:], start=2):
        where = f"{label}: row {hline}, column {_show(name, quote=False) or k}"
        if not name:
            errors.add(where, "bad_header", f"column {k} has no name")
        elif name in seen:
            errors.add(where, "duplicate_column", f"column {_show(name)} appears twice")
        elif name not in columns:
            errors.add(where, *describe(name))
        else:
            seen[name] = k
            positions.append(columns[name])
            continue
        positions.append(-1)
    for name in columns:
        if name not in seen:
            errors.add(f"{label}: column {_show(name, quote=False)}", "missing_column",
                       f"no column {_show(name)} in the header")
    errors.raise_if_any()

    width = len(columns)
    if (len(rows) - 1) * width > MAX_CELLS:
        raise _error(label, "too_many_cells",
                     f"{len(rows) - 1:,} rows x {width} columns is more than {MAX_CELLS:,} "
                     "readings in one table; split the session")
    table = _Table()
    label_rows: dict[str, int] = {}
    for number, fields in rows[1:]:
        if len(fields) != len(header):
            errors.add(f"{label}: row {number}", "ragged_row",
                       f"{len(fields)} fields, the header has {len(header)}")
            continue
        name = fields[0]
        where = f"{label}: row {number}, column {first}"
        if not name:
            errors.add(where, "missing_label", f"every row needs a {first}")
        elif name in label_rows:
            errors.add(where, "duplicate_label", f"{_show(name)} is also on row {label_rows[name]}")
        elif id_column and not _IDENTIFIER.fullmatch(name):
            errors.add(where, "invalid_id",
                       f"{_show(name)} is not an id (1-64 of A-Z a-z 0-9 _ . : -)")
        else:
            label_rows[name] = number
        out: list[Any] = [None] * width
        for col, cell, pos in zip(header[1:], fields[1:], positions, strict=True):
            value = _number(cell)
            if isinstance(value, str):
                if errors.full():  # counted, not described
                    errors.total += 1
                else:
                    errors.add(f"{label}: row {number}, column {_show(col, quote=False)}", value,
                               f"{_show(cell)} {_REASON_TEXT[value]}")
            else:
                out[pos] = value
        table.labels.append(name)
        table.lines.append(number)
        table.cells.append(out)
    errors.raise_if_any()
    if not table.cells:
        raise _error(label, "empty_table", "the table has a header but no rows")
    return table


def parse_lengths(text: str, station_ids: list[str], part: str = "lengths") -> _Table:
    """A lengths table: rows = targets, cells in the order of ``station_ids``."""
    def describe(name: str) -> tuple[str, str]:
        return "unknown_station", f"{_show(name)} is not a station of this session"

    return _parse_table(text, f"{part}.csv", "target",
                        {s: i for i, s in enumerate(station_ids)}, describe)


def parse_angles(text: str, transmitter_ids: list[str], part: str = "angles") -> _Table:
    """An angles table: rows = receivers, cells = [t0 plane 0, t0 plane 1, t1 plane 0, ...]."""
    columns = {f"{t}.{p}": 2 * i + p for i, t in enumerate(transmitter_ids) for p in (0, 1)}
    known = set(transmitter_ids)

    def describe(name: str) -> tuple[str, str]:
        tid, dot, _plane = name.rpartition(".")
        if not dot:
            return "unknown_column", f"{_show(name)}: columns are <transmitter_id>.0 and .1"
        if tid in known:
            return "unknown_column", f"{_show(name)}: the plane must be .0 or .1"
        return "unknown_transmitter", f"{_show(tid)} is not a transmitter of this session"

    return _parse_table(text, f"{part}.csv", "receiver_id", columns, describe, id_column=True)


# --- composing the session -------------------------------------------------------------------


def _ids(data: dict, spec: TableSpec) -> list[str] | None:
    """The column ids the JSON gives (None if it gives none usable: the models will say why)."""
    items = data.get(spec.ids_key)
    if not isinstance(items, list) or not items:
        return None
    if spec.ids_attr is None:
        ids = items
    else:
        if not all(isinstance(i, dict) for i in items):
            return None
        ids = [i.get(spec.ids_attr) for i in items]
    if not all(isinstance(i, str) for i in ids) or len(set(ids)) != len(ids):
        return None
    return ids


def _session_json(part: Part) -> Any:
    if part.media_type not in JSON_MEDIA_TYPES:
        raise _error("session", "unsupported_media_type",
                     f"the session part must be application/json, got {part.media_type}")
    charset = part.params.get("charset", "utf-8").lower()
    if charset not in _CHARSETS:
        raise _error("session", "unsupported_charset", f"charset {_show(charset)}; send UTF-8")
    structure = json_structure_error(part.body, "session")
    if structure is not None:  # before json.loads, which would recurse
        raise TableError([structure])
    try:
        return json.loads(part.body.decode("utf-8"))
    except UnicodeDecodeError:
        raise _error("session", "not_utf8", "the session JSON is not valid UTF-8") from None
    except json.JSONDecodeError as exc:
        raise _error("session", "json_invalid",
                     f"invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None


def _merge_receivers(data: dict, table: _Table, errors: _Collector,
                     label: str) -> list[dict] | None:
    """Receivers in row order, JSON entries merged by id; None if the JSON list is unusable."""
    given = data.get("receivers", [])
    if not isinstance(given, list) or not all(isinstance(r, dict) for r in given):
        return None
    ids = [r.get("id") for r in given]
    if not all(isinstance(i, str) for i in ids) or len(set(ids)) != len(ids):
        return None
    by_id = {r["id"]: (k, r) for k, r in enumerate(given)}
    for k, r in enumerate(given):
        if "angles" in r:
            errors.add(label, "duplicate_table",
                       f"data.receivers[{k}].angles is also given in the session JSON")
    rows = set(table.labels)
    for rid, (k, _r) in by_id.items():
        if rid not in rows:
            errors.add(label, "missing_row",
                       f"receiver {_show(rid)} (data.receivers[{k}]) has no row")
    out = []
    for rid, cells in zip(table.labels, table.cells, strict=True):
        angles = [[cells[2 * t], cells[2 * t + 1]] for t in range(len(cells) // 2)]
        base = by_id.get(rid, (None, {}))[1]
        out.append({**base, "id": rid, "angles": angles})
    return out


def compose_session(body: bytes, content_type: str) -> Any:
    """The JSON-equivalent session (a dict, normally) of a multipart/form-data upload.

    Raises :class:`TableError` for envelope and CSV errors; everything else (types, finite
    numbers, shapes, unknown network) is left to the pydantic models, as for JSON.
    """
    parts = parse_multipart(body, content_type)
    by_name: dict[str, Part] = {}
    for p in parts:
        if p.name in by_name:
            raise _error(_show(p.name, quote=False), "duplicate_part",
                         f"part {_show(p.name)} is given twice")
        by_name[p.name] = p
    if "session" not in by_name:
        raise _error("session", "missing_part", "the upload needs a 'session' part (JSON)")
    envelope = _session_json(by_name.pop("session"))
    kind = envelope.get("kind") if isinstance(envelope, dict) else None
    specs = TABLES.get(kind) if isinstance(kind, str) else None
    if specs is None:
        return envelope  # the models report the kind / envelope error
    for name in by_name:
        if name not in specs:
            allowed = ", ".join(sorted(specs)) or "none"
            raise _error(_show(name, quote=False), "unknown_part",
                         f"a {kind} upload takes no part {_show(name)} (tables: {allowed})")
    data = envelope.get("data")
    if not isinstance(data, dict):
        return envelope
    errors = _Collector()
    composed = dict(data)
    tables: dict[str, _Table] = {}
    for name in sorted(by_name, key=list(specs).index):
        spec, label = specs[name], f"{name}.csv"
        if spec.target != "receivers" and spec.target in data:
            errors.add(label, "duplicate_table",
                       f"data.{spec.target} is also given in the session JSON; send it once")
            continue
        ids = _ids(data, spec)
        if ids is None:
            continue  # the models report what is wrong with the column ids
        text = _decode(by_name[name], label)
        try:
            if spec.target == "receivers":
                table = parse_angles(text, ids, name)
            else:
                table = parse_lengths(text, ids, name)
        except TableError as exc:
            errors.absorb(exc)
            continue
        tables[name] = table
        if spec.target == "receivers":
            receivers = _merge_receivers(data, table, errors, label)
            if receivers is not None:
                composed["receivers"] = receivers
        else:
            composed[spec.target] = table.cells
    if "lengths" in tables and "absolute" in tables:
        for line, a, b in zip(tables["absolute"].lines, tables["absolute"].labels,
                              tables["lengths"].labels, strict=False):
            if a != b:
                errors.add(f"absolute.csv: row {line}, column target", "label_mismatch",
                           f"target {_show(a)} where lengths.csv has {_show(b)} in the same row")
    errors.raise_if_any()
    return {**envelope, "data": composed}
