"""Reading what a damaged or unfinished bag still holds: a storage file cut short (a copy that
stopped, a disk that filled, a writer that was killed) has no index or summary, so rosbags refuses
it whole.  These readers walk the file in storage order instead and stop at the first record or
row they cannot read, saying where (``damage``): every message before it is returned intact.

Only what ``stereowide-bag process`` needs of rosbags' Reader is offered: ``connections`` (id,
topic, msgtype), ``topics[topic].msgcount`` and ``messages(connections)``.  Messages come in
storage order (the recorder's arrival order), not sorted by timestamp."""

from __future__ import annotations

import shutil
import sqlite3
import struct
import sys
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from lz4.frame import decompress as lz4_decompress

if sys.version_info >= (3, 14):
    from compression import zstd
else:
    from backports import zstd  # what rosbags reads zstd with: its dependency, so ours too

MCAP_MAGIC = b"\x89MCAP0\r\n"
_SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x03, 0x04, 0x05, 0x06


@dataclass(frozen=True)
class SalvagedConnection:
    id: int
    topic: str
    msgtype: str


@dataclass(frozen=True)
class _TopicInfo:
    msgtype: str
    msgcount: int


class _Truncated(Exception):
    """A record runs past the end of the data it is in."""


def storage_file(path: Path) -> Path | None:
    """The .db3 / .mcap of a bag directory (or the file itself)."""
    if path.is_file():
        return path
    files = sorted(path.glob("*.db3")) + sorted(path.glob("*.mcap"))
    return files[0] if files else None


class SalvageReader:
    """``with SalvageReader(path) as r: r.messages(...)`` over a .db3 or .mcap (or a bag directory
    holding one); ``writable``: open a sqlite3 file read-write, so that a journal left by a killed
    writer is rolled back (only for files of our own)."""

    def __init__(self, path: Path, writable: bool = False) -> None:
        f = storage_file(Path(path))
        if f is None:
            raise FileNotFoundError(f"no .db3 or .mcap file in {path}")
        self.file = f
        self.kind = "mcap" if f.suffix == ".mcap" else "sqlite3"
        self.writable = writable
        self.damage: str | None = None  # where reading stopped, None when the file read whole
        self.connections: list[SalvagedConnection] = []
        self.topics: dict[str, _TopicInfo] = {}

    def open(self) -> None:
        counts: Counter = Counter()
        conns: dict[int, SalvagedConnection] = {}
        for conn, _, _ in self._walk(conns):
            counts[conn.id] += 1
        if not conns and self.damage:
            raise OSError(f"{self.file}: nothing readable ({self.damage})")
        self.connections = sorted(conns.values(), key=lambda c: c.id)
        self.topics = {c.topic: _TopicInfo(c.msgtype, counts[c.id]) for c in self.connections}

    def close(self) -> None:
        pass

    def __enter__(self) -> "SalvageReader":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def messages(self, connections=None) -> Iterator[tuple[SalvagedConnection, int, bytes]]:
        """(connection, bag timestamp, raw CDR) up to the damage, in storage order."""
        want = None if connections is None else {c.id for c in connections}
        for conn, ts, raw in self._walk({}):
            if want is None or conn.id in want:
                yield conn, ts, raw

    # ------------------------------------------------------------------ sqlite3
    def _walk(self, conns: dict[int, SalvagedConnection]):
        self.damage = None
        if self.kind == "sqlite3":
            yield from self._walk_sqlite(conns)
        else:
            yield from self._walk_mcap(conns)

    def _walk_sqlite(self, conns):
        with tempfile.TemporaryDirectory(prefix="stereowide-salvage-") as tmp:
            yield from self._read_sqlite(conns, Path(tmp))

    def _read_sqlite(self, conns, tmp: Path):
        path, short = self.file, _short_sqlite(self.file)
        if short:
            # sqlite refuses a file shorter than its header says, even the pages it has: a copy
            # padded with empty pages reads up to the first missing one
            have, declared = short
            path = tmp / self.file.name
            with open(self.file, "rb") as src, open(path, "wb") as dst:
                shutil.copyfileobj(src, dst)
                dst.truncate(declared)
        mode = "rw" if self.writable or short else "ro"
        try:
            db = sqlite3.connect(f"file:{path}?mode={mode}", uri=True)
        except sqlite3.Error as exc:
            self.damage = f"cannot open: {exc}"
            return
        last = None
        cut = f"sqlite3 file cut short ({short[0]} of {short[1]} bytes); " if short else ""
        try:
            for cid, topic, msgtype in db.execute("SELECT id, name, type FROM topics"):
                conns[cid] = SalvagedConnection(cid, topic, msgtype)
            # rowid order: the order the recorder inserted them; the timestamp index may be gone
            rows = db.execute("SELECT id, topic_id, timestamp, data FROM messages ORDER BY id")
            for rowid, cid, ts, data in rows:
                if cid not in conns:
                    continue
                last = (rowid, ts)
                yield conns[cid], int(ts), bytes(data)
        except sqlite3.Error as exc:
            where = (
                f"after message row {last[0]} (bag time {last[1]} ns)" if last else "at the start"
            )
            self.damage = f"{cut}sqlite3 file damaged {where}: {exc}"
        finally:
            db.close()
        if cut and self.damage is None:
            self.damage = f"{cut}every message row present was read"

    # ------------------------------------------------------------------ mcap
    def _walk_mcap(self, conns):
        data = self.file.read_bytes()
        if not data.startswith(MCAP_MAGIC):
            self.damage = "not an MCAP file (bad magic at byte 0)"
            return
        schemas: dict[int, str] = {}
        pos = len(MCAP_MAGIC)
        while pos < len(data):
            try:
                op, body, end = _record(data, pos)
            except _Truncated:
                self.damage = f"mcap file cut short at byte offset {pos} (of {len(data)} bytes)"
                if data[pos] == _CHUNK:
                    # an uncompressed chunk cut short: the messages it holds in full are intact
                    inner, complete = _chunk_records(data[pos + 9 :], partial=True)
                    for iop, ibody in inner:
                        yield from _one(iop, ibody, schemas, conns)
                    self.damage += f", inside a chunk after {complete} complete record(s)"
                return
            if op == _CHUNK:
                try:
                    inner, _ = _chunk_records(body)
                except (_Truncated, ValueError, struct.error) as exc:
                    self.damage = f"mcap chunk at byte offset {pos} unreadable: {exc!r}"
                    return
                for iop, ibody in inner:
                    yield from _one(iop, ibody, schemas, conns)
            else:
                yield from _one(op, body, schemas, conns)
            pos = end


def _short_sqlite(path: Path) -> tuple[int, int] | None:
    """(bytes present, bytes the header declares) of a sqlite3 file cut short, else None."""
    with open(path, "rb") as fh:
        head = fh.read(100)
    size = path.stat().st_size
    if len(head) < 100 or not head.startswith(b"SQLite format 3\0"):
        return None
    (page,) = struct.unpack(">H", head[16:18])
    page = 65536 if page == 1 else page
    (pages,) = struct.unpack(">I", head[28:32])
    declared = page * pages
    return (size, declared) if size < declared else None


def _record(buf: bytes, pos: int) -> tuple[int, bytes, int]:
    if pos + 9 > len(buf):
        raise _Truncated
    op = buf[pos]
    (n,) = struct.unpack_from("<Q", buf, pos + 1)
    end = pos + 9 + n
    if end > len(buf):
        raise _Truncated
    return op, buf[pos + 9 : end], end


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    if pos + 4 + n > len(buf):
        raise _Truncated
    return buf[pos + 4 : pos + 4 + n].decode(), pos + 4 + n


def _chunk_records(body: bytes, partial: bool = False) -> tuple[list[tuple[int, bytes]], int]:
    """The records of a chunk, and how many; ``partial``: the chunk is cut short, return the
    records it holds in full (none if it is compressed)."""
    try:
        compression, pos = _string(body, 8 + 8 + 8 + 4)
        (n,) = struct.unpack_from("<Q", body, pos)
    except (_Truncated, struct.error):
        if partial:
            return [], 0
        raise
    records = body[pos + 8 : pos + 8 + n]
    if len(records) != n and not partial:
        raise _Truncated
    if compression and partial:
        return [], 0  # a compressed chunk cut short decompresses to nothing usable
    if compression:
        records = _decompress(compression, records)
    out, p = [], 0
    while p < len(records):
        try:
            op, rbody, p = _record(records, p)
        except _Truncated:
            if partial:
                break
            raise
        out.append((op, rbody))
    return out, len(out)


def _decompress(compression: str, records: bytes) -> bytes:
    """A chunk's records, decompressed as the MCAP writers compress them (rosbag2's mcap plugin:
    zstd by default, or lz4); damaged data is a ValueError naming the compression."""
    if compression not in ("zstd", "lz4"):
        raise ValueError(f"chunk compression {compression!r} is not supported")
    try:
        return zstd.decompress(records) if compression == "zstd" else lz4_decompress(records)
    except (zstd.ZstdError, RuntimeError) as exc:  # lz4.frame raises RuntimeError
        raise ValueError(f"{compression} chunk does not decompress: {exc}") from exc


def _one(op: int, body: bytes, schemas: dict[int, str], conns: dict):
    if op == _SCHEMA:
        (sid,) = struct.unpack_from("<H", body, 0)
        schemas[sid], _ = _string(body, 2)
    elif op == _CHANNEL:
        cid, sid = struct.unpack_from("<HH", body, 0)
        topic, _ = _string(body, 4)
        conns[cid] = SalvagedConnection(cid, topic, schemas.get(sid, ""))
    elif op == _MESSAGE:
        cid, _, log_time = struct.unpack_from("<HIQ", body, 0)
        if cid in conns:
            yield conns[cid], int(log_time), body[22:]
