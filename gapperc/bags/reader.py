"""Reading bags so that damage costs what is damaged, not the whole bag.

One reader per storage, one contract (:class:`StorageReader`): its ``connections`` and a
``messages(ids)`` stream of ``(connection, t_ns, raw)`` that skips what it cannot read and reports
it through ``warn``:

- **mcap** (a bare ``.mcap`` or a ROS 2 folder of them): read front to back with the ``mcap``
  library's stream reader, chunk by chunk; a chunk whose CRC-32 does not match (gapperc's bags carry
  them) is skipped and named, and a cut file yields every chunk before the cut. The summary and
  index at the end are never needed.
- **sqlite3** (a ROS 2 folder of ``.db3``): plain SQL on the ``topics`` and ``messages`` tables; when
  a damaged or cut file stops a query, the rows are read again in small id windows and the
  unreadable ones skipped.
- **ROS 1** (``.bag``): rosbags' indexed reader; a bag whose index is cut off or damaged is read by
  walking its records from the start.

Types are built per connection from the bag's own definition (or gapperc's type store when the bag
has none), only when a message of that connection is decoded: a damaged schema of a topic the
caller never reads cannot fail the bag.
"""
from __future__ import annotations

import bz2
import heapq
import io
import os
import re
import sqlite3
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from mcap.records import Channel, Chunk, ChunkIndex, Footer, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from gapperc.bags.types import CHECKSUMS_TOPIC, BagError, typestore

Warn = Callable[[str], None]


class Suspect(bytes):
    """A message's bytes from an mcap chunk that failed its CRC: used only if they match the
    bag's own checksum of that message."""


@dataclass(frozen=True)
class Connection:
    """One topic of one bag file. ``msgdef`` is the bag's definition of ``msgtype`` ('' when it has
    none), ``msgdef_format`` ``msg`` or ``idl``; ``encoding`` ``cdr`` (ROS 2) or ``ros1``."""

    id: int
    topic: str
    msgtype: str
    msgdef: str
    msgdef_format: str
    encoding: str
    bag: Path


class StorageReader(Protocol):
    path: Path
    files: list[Path]
    """The files it reads."""
    connections: list[Connection]

    def messages(self, ids: set[int]) -> Iterator[tuple[Connection, int, bytes]]: ...

    def last_messages(self, ids: set[int]) -> Iterator[tuple[Connection, int, bytes]]:
        """:meth:`messages`, where a storage can find the latest ones (the checksums) sooner."""
        ...

    def close(self) -> None: ...


DEFINITION_FORMATS = {"ros2msg": "msg", "ros2idl": "idl"}
"""A bag's name for its message definitions' encoding → ``Connection.msgdef_format``."""


def ros2_encoding(fmt, topic: str, warn: Warn) -> str:
    """A ROS 2 topic's message encoding: ``cdr`` where the recorder left it empty (some do, though
    every ROS 2 message is CDR), with a warning; otherwise as recorded."""
    fmt = "" if fmt is None else str(fmt)
    if not fmt.strip():
        warn(f"{topic}: the bag leaves the serialization format empty; read as CDR (the ROS 2 default)")
        return "cdr"
    return fmt


def _natural(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


# -- mcap ---------------------------------------------------------------------------------------
class McapStorage:
    """Every ``.mcap`` file of a bag, streamed; damaged chunks skipped and named. Channels come from
    the summary when its CRC holds, else from a first pass; a damaged chunk still gives up the
    channels it defines (its messages are dropped), so later chunks stay readable."""

    def __init__(self, path: Path, files: list[Path], first_id: int, warn: Warn):
        self.path, self.files, self.warn = path, files, warn
        self.connections, self._by_channel = [], {}
        self._schemas: dict[tuple[int, int], object] = {}
        self._last_chunks: dict[int, list[int]] = {}  # file → offsets of its latest chunks (from the summary)
        self.verify_each = False
        """Set by :class:`BagSet` when the bag lists every message's CRC: a chunk that fails its own
        CRC then gives up its messages, each checked against that list, instead of being dropped."""
        self._next_id = first_id
        for k, f in enumerate(files):
            if not self._summary(f, k):
                for _ in self._records(f, k, decode=False):
                    pass
        if not self.connections:
            raise BagError(f"{path}: no readable topics in the mcap data")

    def _summary(self, f: Path, k: int) -> bool:
        """Register the schemas and channels of ``f``'s summary section if its CRC holds."""
        try:
            with open(f, "rb") as fh:
                fh.seek(0, 2)
                size = fh.tell()
                fh.seek(size - 37)
                op, length, start, _, crc = struct.unpack("<BQQQI", fh.read(29))
                if op != 0x02 or length != 20 or not 8 < start < size - 37 or crc == 0:
                    return False
                fh.seek(start)
                blob = fh.read(size - start)
            if zlib.crc32(blob[:-8 - 4]) != crc:
                return False
            recs = list(StreamReader(io.BytesIO(blob), skip_magic=True).records)
        except Exception:  # noqa: BLE001  no summary, or a damaged one: the first pass finds the channels
            return False
        chunks = [r for r in recs if isinstance(r, ChunkIndex)]
        if chunks:
            end = max(c.message_end_time for c in chunks)
            self._last_chunks[k] = [c.chunk_start_offset for c in chunks if c.message_end_time == end]
        for rec in recs:
            self._add(k, rec)
        return True

    def _add(self, k: int, rec) -> None:
        if isinstance(rec, Schema):
            self._schemas.setdefault((k, rec.id), rec)
        elif isinstance(rec, Channel) and (k, rec.id) not in self._by_channel:
            schema = self._schemas.get((k, rec.schema_id))
            name = schema.name if schema is not None else ""
            fmt = DEFINITION_FORMATS.get(schema.encoding, "") if schema is not None else ""
            text = schema.data.decode("utf-8", "replace") if schema is not None else ""
            conn = Connection(self._next_id, rec.topic, name, text, fmt,
                              ros2_encoding(rec.message_encoding, rec.topic, self.warn), self.files[k])
            self._next_id += 1
            self._by_channel[k, rec.id] = conn
            self.connections.append(conn)

    def _records(self, f: Path, k: int, *, decode: bool, ids: set[int] = frozenset(), start: int = 8,
                 chunks: int | None = None):
        """Schemas and channels (registered), and with ``decode`` the wanted messages, in file order,
        sorted by time within each chunk; from byte ``start`` (past the magic: a damaged magic costs
        nothing), at most ``chunks`` chunks."""
        size = f.stat().st_size
        seen = 0
        with open(f, "rb") as fh:
            fh.seek(start)
            stream = StreamReader(fh, skip_magic=True, emit_chunks=True, record_size_limit=size).records
            while True:
                try:
                    rec = next(stream)
                except StopIteration:
                    return
                except Exception as err:  # noqa: BLE001  a cut or garbled record: the rest is unreachable
                    if decode:
                        self.warn(f"{f.name}: unreadable after chunk {seen} ({type(err).__name__}); "
                                  "the rest is skipped")
                    return
                if isinstance(rec, Footer):
                    return
                if not isinstance(rec, Chunk):
                    self._add(k, rec)
                    continue
                if chunks is not None and seen >= chunks:
                    return
                seen += 1
                try:
                    inner, ok, intact = breakup_chunk(rec, validate_crc=True), True, True
                except Exception as err:  # noqa: BLE001  a CRC mismatch or a garbled chunk
                    inner, ok, intact = self._lenient(rec), self.verify_each, False
                    if decode and ok:
                        self.warn(f"{f.name}: chunk {seen} failed its check ({type(err).__name__}); its messages "
                                  "are checked one by one against the bag's checksums")
                    elif decode:
                        self.warn(f"{f.name}: chunk {seen} skipped ({type(err).__name__}: {err}){self._lost(k, inner)}")
                msgs = []
                for r in inner:
                    if not isinstance(r, Message):
                        self._add(k, r)
                    elif ok and decode:
                        conn = self._by_channel.get((k, r.channel_id))
                        if conn is not None and conn.id in ids:
                            msgs.append((r.log_time, conn.id, conn, r.data if intact else Suspect(r.data)))
                msgs.sort(key=lambda m: (m[0], m[1]))
                yield from ((conn, t, data) for t, _, conn, data in msgs)

    def _lenient(self, chunk) -> list:
        """A damaged chunk's records as far as they parse (for its channels and the warning)."""
        try:
            return breakup_chunk(chunk, validate_crc=False)
        except Exception:  # noqa: BLE001  too damaged to parse
            return []

    def _lost(self, k: int, inner) -> str:
        topics: dict[str, int] = {}
        for r in inner:
            if isinstance(r, Message):
                conn = self._by_channel.get((k, r.channel_id))
                name = conn.topic if conn is not None else f"channel {r.channel_id}"
                topics[name] = topics.get(name, 0) + 1
        return "; it held " + ", ".join(f"{n} x {t}" for t, n in sorted(topics.items())) if topics else ""

    def messages(self, ids: set[int]) -> Iterator[tuple[Connection, int, bytes]]:
        for k, f in enumerate(self.files):
            yield from self._records(f, k, decode=True, ids=ids)

    def last_messages(self, ids: set[int]) -> Iterator[tuple[Connection, int, bytes]]:
        """The wanted messages of the latest chunks the summary lists (where the checksums are),
        without reading the rest; every chunk where there is no summary."""
        for k, f in enumerate(self.files):
            if k in self._last_chunks:
                for offset in self._last_chunks[k]:
                    yield from self._records(f, k, decode=True, ids=ids, start=offset, chunks=1)
            else:
                yield from self._records(f, k, decode=True, ids=ids)

    def close(self) -> None:
        pass


# -- sqlite3 ------------------------------------------------------------------------------------
class Sqlite3Storage:
    """The ``.db3`` files of a ROS 2 bag through plain SQL, read again in id windows when damaged."""

    WINDOW = 64
    MISSES = 4096
    """Ids in a row without a row that end the salvage of a table whose extent is unreadable."""

    def __init__(self, path: Path, files: list[Path], first_id: int, warn: Warn):
        self.path, self.files, self.warn = path, files, warn
        self.connections, self._by_topic = [], {}
        self._dbs = []
        next_id = first_id
        self._scratch: list[Path] = []
        try:
            for f in files:
                db, rows, defs = self._open_either(f)
                self._dbs.append(db)
                for tid, name, typ, fmt in rows:
                    text, dfmt = defs.get(typ, ("", ""))
                    conn = Connection(next_id, str(name), str(typ), text, dfmt, ros2_encoding(fmt, str(name), warn), f)
                    next_id += 1
                    self._by_topic[f, tid] = conn
                    self.connections.append(conn)
        except BaseException:  # the databases opened so far and the salvage copies go
            self.close()
            raise

    def _open_either(self, f: Path):
        """The database ``f``, or a salvage copy of its whole pages when it is cut off."""
        try:
            return self._open(f)
        except sqlite3.Error as err:  # a cut file: its header promises pages that are gone
            try:
                opened = self._open(self._whole_pages(f))
            except (sqlite3.Error, OSError, struct.error):
                raise BagError(f"{f}: not a readable sqlite3 bag ({type(err).__name__}: {err})") from err
            self.warn(f"{f.name}: cut or damaged ({err}); reading the rows its pages still hold")
            return opened

    def _open(self, f: Path):
        db = sqlite3.connect(f"file:{f}?mode=ro&immutable=1", uri=True)
        try:
            rows = db.execute("SELECT id, name, type, serialization_format FROM topics").fetchall()
            return db, rows, self._definitions(db)
        except BaseException:
            db.close()
            raise

    def _whole_pages(self, f: Path) -> Path:
        """A temporary copy of a cut database with its header's page count set to the whole pages
        it still has (sqlite refuses a file shorter than its header says). The bag is never touched."""
        import tempfile

        data = bytearray(f.read_bytes())
        (page,) = struct.unpack_from(">H", data, 16)
        page = 65536 if page == 1 else page
        n = len(data) // page
        del data[n * page:]
        struct.pack_into(">I", data, 28, n)
        tmp = Path(tempfile.mkdtemp(prefix="gapperc-salvage-")) / f.name
        tmp.write_bytes(bytes(data))
        self._scratch.append(tmp)
        return tmp

    @staticmethod
    def _definitions(db) -> dict[str, tuple[str, str]]:
        try:
            rows = db.execute("SELECT topic_type, encoding, encoded_message_definition "
                              "FROM message_definitions").fetchall()
        except sqlite3.Error:  # schema version < 4: no definitions in the bag
            return {}
        return {t: (d, DEFINITION_FORMATS.get(e, "")) for t, e, d in rows if d}

    def messages(self, ids: set[int]) -> Iterator[tuple[Connection, int, bytes]]:
        for f, db in zip(self.files, self._dbs):
            tids = [tid for (ff, tid), c in self._by_topic.items() if ff == f and c.id in ids]
            if not tids:
                continue
            marks = ",".join("?" * len(tids))
            done, odd = 0, [0]
            try:
                query = (f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) "
                         "ORDER BY timestamp, id")
                for tid, t, data in db.execute(query, tids):
                    done += 1
                    yield from self._row(f, tid, t, data, odd)
            except sqlite3.Error as err:
                self.warn(f"{f.name}: damaged after {done} messages ({err}); reading the rest row by row")
                yield from self._salvage(f, db, tids, marks, skip=done, odd=odd)
            if odd[0]:
                self.warn(f"{f.name}: {odd[0]} message row(s) skipped: a timestamp that is not an integer, or "
                          "data that is not a BLOB")

    def _row(self, f: Path, tid, t, data, odd: list[int]):
        """The message of one row, or nothing (counted in ``odd``) when its timestamp is not an
        integer (NULL, text) or its data not bytes (TEXT, NULL): a bag some other tool wrote."""
        if isinstance(t, int) and not isinstance(t, bool) and isinstance(data, (bytes, memoryview)):
            yield self._by_topic[f, tid], t, bytes(data)
        else:
            odd[0] += 1

    def _salvage(self, f: Path, db, tids, marks, skip: int, odd: list[int]):
        """The rows of ``tids`` by id windows (unreadable windows row by row) up to the table's last
        id, or, where that is unreadable too, until MISSES ids in a row give nothing; ``skip`` rows
        (in time order) were already given."""
        try:
            hi = db.execute("SELECT max(id) FROM messages").fetchone()[0] or 0
        except sqlite3.Error:
            hi = None
        rows, lo, empty = [], 1, 0
        bad = tail = 0  # unreadable ids before the last readable row, and after it
        q = f"SELECT id, topic_id, timestamp, data FROM messages WHERE id >= ? AND id < ? AND topic_id IN ({marks})"
        q_any = "SELECT count(*) FROM messages WHERE id >= ? AND id < ?"
        while (lo <= hi) if hi is not None else (empty < self.MISSES):
            try:
                got = db.execute(q, (lo, lo + self.WINDOW, *tids)).fetchall()
                found = db.execute(q_any, (lo, lo + self.WINDOW)).fetchone()[0]
                rows += got
            except sqlite3.Error:
                found = 0
                for i in range(lo, lo + self.WINDOW):
                    try:
                        if db.execute(q_any, (i, i + 1)).fetchone()[0]:
                            found += 1
                            rows += db.execute(q, (i, i + 1, *tids)).fetchall()
                            bad, tail = bad + tail, 0
                    except sqlite3.Error:
                        tail += 1
            if found:
                bad, tail = bad + tail, 0
            empty = 0 if found else empty + self.WINDOW
            lo += self.WINDOW
        if bad:
            self.warn(f"{f.name}: {bad} message rows unreadable, skipped")
        if tail:
            self.warn(f"{f.name}: the message table is unreadable past the last row read")
        rows.sort(key=lambda r: (_sql_order(r[2]), r[0]))  # as ORDER BY timestamp, id
        for _, tid, t, data in rows[skip:]:
            yield from self._row(f, tid, t, data, odd)

    last_messages = messages

    def close(self) -> None:
        import shutil

        for db in self._dbs:
            db.close()
        for tmp in self._scratch:
            shutil.rmtree(tmp.parent, ignore_errors=True)


# -- ROS 1 --------------------------------------------------------------------------------------
class Ros1Storage:
    """A ROS 1 bag: rosbags' indexed reader, or the records walked from the start when the index is
    cut off or damaged."""

    def __init__(self, path: Path, first_id: int, warn: Warn):
        self.path, self.warn, self.files = path, warn, [path]
        self.connections = []
        self._indexed = None
        try:
            from rosbags.rosbag1 import Reader

            self._indexed = Reader(path)
            self._indexed.open()
            self._raw = {c.id: c for c in self._indexed.connections}
            for c in self._indexed.connections:
                self.connections.append(Connection(first_id + c.id, c.topic, c.msgtype, c.msgdef.data, "msg", "ros1",
                                                   path))
        except Exception as err:  # noqa: BLE001  no index: walk the records
            self._indexed = None
            self.warn(f"{path.name}: index unreadable ({type(err).__name__}); reading the records from the start")
            self._walk_conns = {}
            for _ in self._walk(first_id, {}):
                pass
            self.connections = list(self._walk_conns.values())
            if not self.connections:
                raise BagError(f"{path}: not a readable ROS 1 bag ({type(err).__name__}: {err})") from err
        self._first = first_id

    def messages(self, ids: set[int]) -> Iterator[tuple[Connection, int, bytes]]:
        if self._indexed is None:
            yield from self._walk(self._first, ids)
            return
        by_id = {c.id: c for c in self.connections}
        wanted = [self._raw[c.id - self._first] for c in self.connections if c.id in ids]
        n = 0
        try:
            for raw_conn, t, data in self._indexed.messages(connections=wanted):
                yield by_id[self._first + raw_conn.id], int(t), bytes(data)
                n += 1
        except Exception as err:  # noqa: BLE001  a damaged chunk part-way through
            self.warn(f"{self.path.name}: unreadable after {n} messages ({type(err).__name__}); the rest is skipped")

    last_messages = messages

    def close(self) -> None:
        if self._indexed is not None:
            self._indexed.close()

    def _walk(self, first_id: int, ids: set[int]):
        """Bag v2.0 records in file order: connections registered, wanted messages yielded."""
        data = self.path.read_bytes()
        if not data.startswith(b"#ROSBAG V2.0\n"):
            raise BagError(f"{self.path}: not a ROS 1 bag (no #ROSBAG V2.0 magic)")
        yield from self._records(memoryview(data)[13:], first_id, ids)

    def _records(self, buf, first_id, ids):
        """The records of ``buf`` (the bag after its magic, or a chunk's content); a record that does
        not parse ends the walk (its length cannot be trusted), a garbled connection or message
        record is skipped."""
        pos = 0
        while pos + 8 <= len(buf):
            try:
                (hlen,) = struct.unpack_from("<I", buf, pos)
                header = _ros1_header(buf[pos + 4:pos + 4 + hlen])
                (dlen,) = struct.unpack_from("<I", buf, pos + 4 + hlen)
                body = buf[pos + 8 + hlen:pos + 8 + hlen + dlen]
                if len(body) < dlen:
                    raise ValueError("cut off")
            except (struct.error, ValueError, KeyError) as err:
                if ids:
                    self.warn(f"{self.path.name}: unreadable from byte {pos} ({err}); the rest is skipped")
                return
            pos += 8 + hlen + dlen
            op = header.get("op", b"\0")[:1]
            if op == b"\x05":  # chunk
                try:
                    unpack = {b"none": bytes, b"bz2": bz2.decompress, b"lz4": _lz4}[header.get("compression", b"none")]
                    content = memoryview(unpack(bytes(body)))
                except Exception as err:  # noqa: BLE001  a damaged chunk: skip it
                    if ids:
                        self.warn(f"{self.path.name}: chunk at byte {pos} skipped ({type(err).__name__})")
                    continue
                yield from self._records(content, first_id, ids)
                continue
            try:
                if op == b"\x07":  # connection
                    cid = first_id + struct.unpack("<I", header["conn"])[0]
                    if cid not in self._walk_conns:
                        fields = _ros1_header(body)
                        self._walk_conns[cid] = Connection(
                            cid, header["topic"].decode(), _ros1_type(fields["type"].decode()),
                            fields.get("message_definition", b"").decode("utf-8", "replace"), "msg", "ros1", self.path)
                elif op == b"\x02" and ids:  # message data
                    cid = first_id + struct.unpack("<I", header["conn"])[0]
                    if cid in ids and cid in self._walk_conns:
                        sec, nsec = struct.unpack("<II", header["time"])
                        yield self._walk_conns[cid], sec * 1_000_000_000 + nsec, bytes(body)
            except (KeyError, struct.error, ValueError) as err:  # a garbled record: skip it
                if ids:
                    self.warn(f"{self.path.name}: record at byte {pos} skipped ({type(err).__name__})")


def _sql_order(v) -> tuple:
    """SQLite's order of values of mixed types: NULL, numbers, text, then BLOBs."""
    if v is None:
        return (0, 0)
    if isinstance(v, (int, float)):
        return (1, v)
    return (2, v) if isinstance(v, str) else (3, bytes(v))


def _lz4(data: bytes) -> bytes:
    import lz4.frame

    return lz4.frame.decompress(data)


def _ros1_type(t: str) -> str:
    pkg, _, name = t.partition("/")
    return f"{pkg}/msg/{name}" if name and "/msg/" not in t else t


def _ros1_header(buf) -> dict[str, bytes]:
    out, pos, buf = {}, 0, bytes(buf)
    while pos + 4 <= len(buf):
        (n,) = struct.unpack_from("<I", buf, pos)
        field = buf[pos + 4:pos + 4 + n]
        if len(field) < n or b"=" not in field:
            raise ValueError("garbled record header")
        k, _, v = field.partition(b"=")
        out[k.decode("ascii", "replace")] = v
        pos += 4 + n
    return out


# -- a set of bags ------------------------------------------------------------------------------
class BagSet:
    """Every bag named, opened with its storage's reader: connections of all of them, messages merged
    in time order, and decoding with a type built per connection. Each bag must open, or the error
    names it."""

    def __init__(self, paths: Iterable[str | Path], warn: Warn):
        self.warn = warn
        self.storages: list[StorageReader] = []
        next_id = 0
        read_by: dict[str, Path] = {}  # every file read, by its real path → the bag named that reads it
        try:
            for p in map(Path, paths):
                self.storages.append(open_storage(p, next_id, warn))
                next_id = max((c.id for c in self.storages[-1].connections), default=next_id) + 1
                for f in self.storages[-1].files:
                    first = read_by.setdefault(os.path.realpath(f), p)
                    if first is not p:
                        raise BagError(f"{p}: the same bag as {first}, named twice; name each bag once")
        except BaseException:  # a later bag does not open: close the ones that did
            self.close()
            raise
        self.connections = [c for s in self.storages for c in s.connections if c.topic != CHECKSUMS_TOPIC]
        self._types: dict[int, object] = {}  # connection id → its store (or why it has none)
        self._base: dict[str, object] = {}  # gapperc's store per distro, for bags without definitions
        self._shared: dict[str, object] = {}  # every definition the bags carry, per encoding
        self._expected: dict[tuple[int, int], set[int]] = {}
        self._checked: set[int] = set()  # connections whose every message is checked (sqlite3, ROS 1)
        for s in self.storages:
            expected = self._checksums(s)
            self._expected.update(expected)
            if expected and isinstance(s, McapStorage):
                s.verify_each = True  # its chunks are checked whole; a failed chunk's messages one by one
            elif expected:
                self._checked |= {c.id for c in s.connections}

    def _checksums(self, storage) -> dict[tuple[int, int], set[int]]:
        """(connection id, t_ns) → CRC-32s that ``storage``'s checksum message lists; empty when it
        has none (a foreign bag, an mcap) or it is unreadable (warned)."""
        conn = next((c for c in storage.connections if c.topic == CHECKSUMS_TOPIC), None)
        if conn is None:
            return {}
        try:
            _, _, raw = next(iter(storage.last_messages({conn.id})))
            msg = self.deserialize(raw, conn)
            ids = {c.topic: c.id for c in storage.connections}
            out: dict[tuple[int, int], set[int]] = {}
            for ti, t, crc in zip(msg.topic, msg.stamp_ns, msg.crc32):
                out.setdefault((ids.get(msg.topics[ti], -1), int(t)), set()).add(int(crc))
            return out
        except Exception as err:  # noqa: BLE001  damaged, or cut off with the rest of the bag
            self.warn(f"{storage.path.name}: its checksums are unreadable ({type(err).__name__}); damaged messages "
                      "cannot be told from whole ones")
            return {}

    def intact(self, conn: Connection, t_ns: int, raw: bytes) -> bool:
        """False when ``raw`` at ``t_ns`` must match one of the bag's checksums (every message of a
        sqlite3 or ROS 1 bag that lists them, a :class:`Suspect` of an mcap) and matches none."""
        if isinstance(raw, Suspect) or conn.id in self._checked:
            return zlib.crc32(raw) in self._expected.get((conn.id, t_ns), ())
        return True

    def messages(self, conns: Iterable[Connection]) -> Iterator[tuple[Connection, int, bytes]]:
        ids = {c.id for c in conns}
        streams = [s.messages(ids) for s in self.storages if any(c.id in ids for c in s.connections)]
        if len(streams) == 1:
            yield from streams[0]
            return
        yield from heapq.merge(*streams, key=lambda m: m[1])

    def close(self) -> None:
        for s in self.storages:
            s.close()

    def __enter__(self) -> BagSet:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def deserialize(self, raw: bytes, conn: Connection):
        """The message, decoded with the bag's own definition of its type (gapperc's store where the
        bag has none). Raises BagError for a type that cannot be built or bytes that do not decode."""
        ts = self._types.get(conn.id)
        if ts is None:
            ts = self._types[conn.id] = self._store_for(conn)
        if isinstance(ts, BagError):
            raise ts
        try:
            if conn.encoding == "ros1":
                return ts.deserialize_ros1(raw, conn.msgtype)
            return ts.deserialize_cdr(raw, conn.msgtype)
        except Exception as err:  # noqa: BLE001  rosbags raises many types for damaged bytes
            raise BagError(f"undecodable {conn.msgtype} ({type(err).__name__})") from err

    def _store_for(self, conn: Connection):
        """A type store that decodes ``conn``, or the BagError that says why none can: the set's
        shared store with the bag's definition registered (a store of its own when it conflicts with
        another bag's), or gapperc's store where the bag defines nothing."""
        from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

        if conn.encoding not in ("cdr", "ros1"):
            return BagError(f"{conn.topic}: unknown message encoding {conn.encoding!r}")
        distro = "noetic" if conn.encoding == "ros1" else "humble"
        if distro not in self._base:
            self._base[distro] = typestore(distro)
        if not conn.msgdef.strip():
            if conn.msgtype not in self._base[distro].types:
                return BagError(f"{conn.topic}: type {conn.msgtype} is neither defined in the bag nor known")
            return self._base[distro]
        try:
            if conn.msgdef_format == "idl":
                sep = "=" * 80 + "\n"
                parts = conn.msgdef.split(sep)[1:] if conn.msgdef.startswith(f"{sep}IDL: ") else [f"x\n{conn.msgdef}"]
                typs = {}
                for part in parts:
                    typs.update(get_types_from_idl(part.split("\n", 1)[1]))
            else:
                typs = get_types_from_msg(conn.msgdef, conn.msgtype)
        except Exception as err:  # noqa: BLE001  a damaged or foreign definition
            if conn.msgtype in self._base[distro].types:
                return self._base[distro]
            return BagError(f"{conn.topic}: the bag's definition of {conn.msgtype} does not parse "
                            f"({type(err).__name__})")
        shared = self._shared.setdefault(distro, get_typestore(Stores.EMPTY))
        try:
            shared.register(typs)
            return shared
        except Exception:  # noqa: BLE001  another bag defines the same type otherwise
            own = get_typestore(Stores.EMPTY)
            own.register(typs)
            return own


def _regular(path: Path) -> None:
    """Refuse a bag file that is not a regular file: a FIFO would block the read forever, a device
    (``/dev/zero``) never ends."""
    import stat

    try:
        mode = path.stat().st_mode
    except OSError as err:
        raise BagError(f"{path}: cannot be read ({err.strerror or err})") from None
    if not stat.S_ISREG(mode):
        raise BagError(f"{path}: not a regular file (a FIFO, device or socket); a bag is read from regular files only")


def open_storage(path: Path, first_id: int, warn: Warn) -> StorageReader:
    """The reader for ``path``: a bare ``.mcap``, a ROS 1 ``.bag`` or a ROS 2 folder."""
    from gapperc.files import note_input

    note_input(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag" + (" (a symbolic link that leads nowhere, or in a loop)"
                                                  if path.is_symlink() else ""))
    if not path.is_dir():
        _regular(path)
        if path.suffix == ".mcap":
            return McapStorage(path, [path], first_id, warn)
        if path.suffix == ".bag":
            return Ros1Storage(path, first_id, warn)
        if path.suffix == ".db3":
            return Sqlite3Storage(path, [path], first_id, warn)
        raise BagError(f"{path}: not a bag (a ROS 2 folder, a .mcap, a .db3 or a ROS 1 .bag)")
    mcaps = sorted(path.glob("*.mcap"), key=_natural)
    dbs = sorted(path.glob("*.db3"), key=_natural)
    for f in mcaps + dbs:
        _regular(f)
    if mcaps and dbs:
        raise BagError(f"{path}: holds both .mcap and .db3 files ({mcaps[0].name}, {dbs[0].name}); a ROS 2 bag has "
                       "one storage: name each bag's folder or files on their own")
    if mcaps:
        return McapStorage(path, mcaps, first_id, warn)
    if dbs:
        return Sqlite3Storage(path, dbs, first_id, warn)
    if any(path.glob("*.mcap.*")) or any(path.glob("*.db3.*")):
        raise BagError(f"{path}: file-compressed bags are not supported; decompress it first (ros2 bag convert)")
    raise BagError(f"{path}: a folder without .mcap or .db3 files is not a bag")
