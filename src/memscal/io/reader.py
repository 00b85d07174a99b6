"""Read a calibration log (docs/log-format.md) by streaming its MCAP chunks.

The reader never loads the file at once: it reads one chunk at a time through a file handle
(with the MCAP summary's chunk index when the file was closed properly, else by scanning the
records in order). A file without summary/footer (the writer was killed, or is still writing)
is read up to its last complete record; ``complete`` is False and ``truncated_at_byte`` says
where the readable part ends. Rate-form IMU batches (ImuRateBatch) are returned as increments
``rate * dt`` with ``dt`` the time difference to the previous sample of the topic; the first
sample of a topic uses the nominal period from the metadata. Channels on other topics are
ignored (``channels()`` lists them). Every problem is a LogFormatError naming the file and,
where relevant, the channel, message time and field.

Public names:
    LogReader(path)     .metadata, .format, .complete, .truncated_at_byte, .file_size,
                        .channels() -> list[ChannelInfo],
                        .iter_mems / .iter_reference / .iter_reference_imu / .iter_gnss
                            (start_s=None, end_s=None) -> Iterator of record batches,
                        .iter_batches(topics, start_s, end_s) -> Iterator[(topic, record)],
                        .read() -> CalibrationLog
    ChannelInfo         one channel: topic, schema, messages, samples, first/last time (s)
    read_log(path) -> CalibrationLog (memscal.io.validate.read_validated also checks it)

Times in s. Sample windows ``start_s <= time_s <= end_s`` read the file from its start (the
rate conversion needs the previous sample) and skip the chunks after ``end_s``; they assume
that time increases on a topic.
"""

from __future__ import annotations

import io
import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from memscal.errors import LogFormatError
from memscal.io import schemas as S
from memscal.io.cdr import CdrError, decode_batch, decode_times
from memscal.io.records import CalibrationLog, GnssFixes, ImuSamples, ReferenceNav

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORDS = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.CHUNK: Chunk,
            Opcode.METADATA: Metadata}
#: Record class and field layout (after rate conversion) of each data topic.
_RECORD_TYPES = {S.TOPIC_MEMS: (ImuSamples, S.IMU_INCREMENTS),
                 S.TOPIC_REFERENCE: (ReferenceNav, S.REFERENCE_NAV),
                 S.TOPIC_REFERENCE_IMU: (ImuSamples, S.IMU_INCREMENTS),
                 S.TOPIC_GNSS: (GnssFixes, S.GNSS_FIX)}


@dataclass
class ChannelInfo:
    """One MCAP channel of a log. ``samples`` and times are None where they are not known
    (channels that memscal does not read); ``problem`` says why a memscal topic is unusable."""

    topic: str
    schema: str
    schema_encoding: str
    message_encoding: str
    messages: int
    samples: int | None
    first_time_s: float | None
    last_time_s: float | None
    known: bool
    problem: str | None = None

    @property
    def duration_s(self) -> float | None:
        if self.first_time_s is None or self.last_time_s is None:
            return None
        return self.last_time_s - self.first_time_s


class _Columns:
    """Growable per-field output arrays of one topic, filled in place message by message."""

    def __init__(self, schema: S.BatchSchema, capacity: int) -> None:
        self.fields = schema.fields
        self.capacity = max(int(capacity), 0)
        self.n = 0
        self.data: dict[str, np.ndarray | None] | None = None

    def _alloc(self, f: S.Field, capacity: int) -> np.ndarray:
        shape = (capacity,) if f.width == 1 else (capacity, f.width)
        return np.empty(shape, dtype=np.dtype(f.dtype).newbyteorder("="))

    def append(self, n: int, arrays: dict, where: str) -> None:
        if self.data is None:
            self.capacity = max(self.capacity, n)
            self.data = {f.name: None if arrays[f.name] is None else self._alloc(f, self.capacity)
                         for f in self.fields}
        for f in self.fields:
            if (arrays[f.name] is None) != (self.data[f.name] is None) and n:
                state = "missing" if arrays[f.name] is None else "present"
                raise LogFormatError(f"{where}: optional field {f.name} is {state} here but "
                                     "not in earlier messages of the channel")
        if self.n + n > self.capacity:
            self.capacity = max(2 * self.capacity, self.n + n)
            for f in self.fields:
                old = self.data[f.name]
                if old is not None:
                    self.data[f.name] = self._alloc(f, self.capacity)
                    self.data[f.name][:self.n] = old[:self.n]
        for name, out in self.data.items():
            if out is not None:
                out[self.n:self.n + n] = arrays[name]
        self.n += n

    def arrays(self) -> dict[str, np.ndarray | None]:
        out = {}
        for f in self.fields:
            arr = None if self.data is None else self.data[f.name]
            if arr is not None and self.n < 0.9 * len(arr):
                arr = arr[:self.n].copy()
            elif arr is not None:
                arr = arr[:self.n]
            out[f.name] = arr
        return out


class LogReader:
    """A calibration log opened for streaming reads. Also a context manager."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._src = str(self.path)
        self.truncated_at_byte: int | None = None
        self._channel_cache: list[ChannelInfo] | None = None
        with self._open() as f:
            self.file_size = os.fstat(f.fileno()).st_size
            magic = f.read(len(MCAP_MAGIC))
            if magic != MCAP_MAGIC:
                what = "an empty file" if not magic else f"starts with {magic[:8]!r}"
                raise LogFormatError(f"{self._src}: not an MCAP file ({what}); a memscal log is "
                                     "one MCAP file, see docs/log-format.md")
            self.complete, self._summary, records = self._load_summary(f)
            if self._summary is not None and not (self._summary.chunk_indexes and
                                                  self._summary.channels and
                                                  self._summary.schemas):
                self._summary = None  # not indexed (unchunked, or no channels): scan instead
            if records is None:
                records = self._scan_metadata(f)
            if not self.complete:
                self.truncated_at_byte = self._readable_end(f)
        if S.METADATA_RECORD not in records:
            cut = "" if self.complete else " (or the file is cut before it)"
            raise LogFormatError(f"{self._src}: no {S.METADATA_RECORD!r} metadata record{cut}: "
                                 "not a memscal calibration log (see docs/log-format.md)")
        self.metadata, self.format = S.metadata_from_record(records[S.METADATA_RECORD],
                                                            self._src)
        self._stats = self._parse_stats(records.get(S.STATS_RECORD)) if self.complete else None

    # -- opening -----------------------------------------------------------------------------
    def _open(self):
        try:
            return open(self.path, "rb")
        except FileNotFoundError:
            raise LogFormatError(f"{self._src}: log file not found") from None
        except IsADirectoryError:
            raise LogFormatError(f"{self._src}: is a directory, not a log file") from None
        except OSError as exc:
            raise LogFormatError(f"{self._src}: cannot open log: {exc.strerror}") from None

    def _load_summary(self, f):
        """(has a footer, summary or None, {metadata name: dict} or None if not indexed)."""
        f.seek(-len(MCAP_MAGIC), os.SEEK_END)
        if f.read() != MCAP_MAGIC:
            return False, None, None  # cut or still being written: no footer
        try:
            f.seek(0)
            reader = SeekingReader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None or not summary.metadata_indexes:
                return True, summary, None
            # in file order: of two records with one name the last wins (a capture writes
            # memscal.log again on close, with what it learned while recording)
            return True, summary, {m.name: m.metadata for m in reader.iter_metadata()}
        except Exception:  # any damage at the end: fall back to reading the records in order
            return False, None, None

    def _scan_metadata(self, f) -> dict[str, dict[str, str]]:
        out = {}
        for _, rec in self._records(f):
            if isinstance(rec, Metadata):
                out[rec.name] = rec.metadata
                if rec.name == S.METADATA_RECORD and not self.complete:
                    break  # the stats record exists only in closed files
        return out

    def _readable_end(self, f) -> int:
        """Byte offset where the last complete top-level record ends (reads headers only)."""
        end = len(MCAP_MAGIC)
        for offset, _, length in self._walk(f):
            end = offset + 9 + length
        return end

    def _parse_stats(self, record: dict[str, str] | None) -> dict[str, dict] | None:
        try:
            return None if record is None else {k: json.loads(v) for k, v in record.items()}
        except ValueError:
            return None  # a damaged statistics record only costs a scan

    def close(self) -> None:
        """Nothing stays open between calls; kept for symmetry with LogWriter."""

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- MCAP records ------------------------------------------------------------------------
    def _walk(self, f) -> Iterator[tuple[int, int, int]]:
        """(offset, opcode, body length) of the complete top-level records before the footer,
        in file order, with ``f`` positioned at the body; stops where the file is cut."""
        offset = len(MCAP_MAGIC)
        while True:
            f.seek(offset)
            head = f.read(9)
            if len(head) < 9:
                return
            opcode, length = struct.unpack("<BQ", head)
            if offset + 9 + length > self.file_size or opcode == Opcode.FOOTER:
                return
            yield offset, opcode, length
            offset += 9 + length

    def _records(self, f) -> Iterator[tuple[int, object]]:
        """(offset, record) of the data section's Schema, Channel, Message, Chunk and Metadata
        records, stopping quietly where the file is cut."""
        for offset, opcode, length in self._walk(f):
            if opcode == Opcode.DATA_END:
                return
            cls = _RECORDS.get(opcode)
            if cls is None and opcode != Opcode.MESSAGE:
                continue  # message indexes and records memscal does not use
            stream = ReadDataStream(io.BytesIO(f.read(length)))
            try:
                rec = Message.read(stream, length) if cls is None else cls.read(stream)
            except Exception as exc:
                raise LogFormatError(f"{self._src}: corrupt MCAP record (opcode "
                                     f"0x{opcode:02x}) at byte {offset}: {exc}") from None
            yield offset, rec

    def _chunk_records(self, offset: int, chunk: Chunk) -> list:
        try:
            return breakup_chunk(chunk, validate_crc=True)
        except Exception as exc:
            raise LogFormatError(
                f"{self._src}: corrupt chunk at byte {offset} (messages "
                f"{chunk.message_start_time / 1e9:.3f}-{chunk.message_end_time / 1e9:.3f} s): "
                f"{exc}") from None

    def _raw(self, f, wanted: set[int] | None, end_ns: int | None) -> Iterator[object]:
        """Schema, Channel and Message records in file order (chunks opened one at a time)."""
        if self._summary is None:
            for offset, rec in self._records(f):
                if isinstance(rec, Chunk):
                    if end_ns is None or rec.message_start_time <= end_ns:
                        yield from self._chunk_records(offset, rec)
                elif not isinstance(rec, Metadata):
                    yield rec
            return
        for ci in sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            if end_ns is not None and ci.message_start_time > end_ns:
                continue
            if wanted is not None and ci.message_index_offsets and \
                    not wanted.intersection(ci.message_index_offsets):
                continue
            f.seek(ci.chunk_start_offset)
            head = f.read(9)
            body = f.read(ci.chunk_length - 9)
            if len(head) < 9 or head[0] != Opcode.CHUNK or len(body) != ci.chunk_length - 9:
                raise LogFormatError(f"{self._src}: chunk index points to byte "
                                     f"{ci.chunk_start_offset}, where there is no chunk")
            try:
                chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
            except Exception as exc:
                raise LogFormatError(f"{self._src}: corrupt chunk at byte "
                                     f"{ci.chunk_start_offset}: {exc}") from None
            yield from self._chunk_records(ci.chunk_start_offset, chunk)

    def _codec(self, channel: Channel, schema: Schema | None) -> S.BatchSchema | None:
        """The batch schema to decode a memscal topic with; None for other topics."""
        accepted = S.TOPIC_SCHEMAS.get(channel.topic)
        if accepted is None:
            return None
        for s in accepted:
            if schema is not None and schema.name == s.name and \
                    schema.encoding == S.SCHEMA_ENCODING and \
                    channel.message_encoding == S.MESSAGE_ENCODING:
                return s
        got = "no schema" if schema is None else \
            f"schema {schema.name!r} ({schema.encoding or 'no encoding'})"
        raise LogFormatError(
            f"{self._src}: channel {channel.topic} has {got} with message encoding "
            f"{channel.message_encoding!r}; memscal reads "
            f"{' or '.join(s.name for s in accepted)} (ros2msg, cdr) on it")

    def _messages(self, topics: Iterable[str] | None, end_ns: int | None = None,
                  strict: bool = True) -> Iterator[tuple[Channel, Schema | None,
                                                         S.BatchSchema | None, Message]]:
        """(channel, schema, codec, message) of ``topics`` (None: all) in file order. The codec
        is None for other topics; a wrong schema raises, or gives codec None if not strict."""
        topics = None if topics is None else set(topics)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        wanted = None
        if self._summary is not None:
            schemas.update(self._summary.schemas)
            channels.update(self._summary.channels)
            if topics is not None:
                wanted = {cid for cid, ch in channels.items() if ch.topic in topics}
        resolved: dict[int, tuple | None] = {}
        with self._open() as f:
            for rec in self._raw(f, wanted, end_ns):
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    if end_ns is not None and rec.log_time > end_ns:
                        continue
                    if rec.channel_id not in resolved:
                        resolved[rec.channel_id] = self._resolve(rec, channels, schemas, topics,
                                                                 strict)
                    entry = resolved[rec.channel_id]
                    if entry is not None:
                        yield *entry, rec

    def _resolve(self, msg: Message, channels, schemas, topics, strict: bool):
        ch = channels.get(msg.channel_id)
        if ch is None:
            raise LogFormatError(f"{self._src}: message at t={msg.log_time / 1e9:.6f} s has "
                                 f"channel id {msg.channel_id} without a Channel record")
        if topics is not None and ch.topic not in topics:
            return None
        schema = schemas.get(ch.schema_id)
        try:
            return ch, schema, self._codec(ch, schema)
        except LogFormatError:
            if strict:
                raise
            return ch, schema, None

    # -- decoding ----------------------------------------------------------------------------
    def _nominal_period(self, topic: str) -> float:
        key = S.RATE_FIELDS[topic]
        rate = getattr(self.metadata, key)
        if rate is None or not rate > 0:
            raise LogFormatError(f"{self._src}: channel {topic} holds rates (ImuRateBatch); "
                                 f"converting them to increments needs metadata {key} > 0, "
                                 f"got {rate}")
        return 1.0 / rate

    def _views(self, topics: Iterable[str], start_s: float | None = None,
               end_s: float | None = None) -> Iterator[tuple[str, int, dict]]:
        """(topic, n, {record field: read-only array}) per message, rates converted."""
        end_ns = None if end_s is None else S.ns_from_s(end_s) + 1
        prev: dict[str, float] = {}
        for ch, _, codec, msg in self._messages(topics, end_ns):
            try:
                n, arrays = decode_batch(codec, msg.data)
            except CdrError as exc:
                raise LogFormatError(f"{self._src}: channel {ch.topic}, message at "
                                     f"t={msg.log_time / 1e9:.6f} s: {exc}") from None
            if n == 0:
                continue
            t = arrays["time_s"]
            if codec is S.IMU_RATES:
                dt = np.empty_like(t)
                dt[0] = t[0] - prev[ch.topic] if ch.topic in prev \
                    else self._nominal_period(ch.topic)
                dt[1:] = t[1:] - t[:-1]
                arrays = {"time_s": t, "dtheta_rad": arrays["rate_rad_s"] * dt[:, None],
                          "dvel_m_s": arrays["specific_force_m_s2"] * dt[:, None],
                          "counter": arrays["counter"], "temperature_c": arrays["temperature_c"]}
            prev[ch.topic] = float(t[-1])
            if start_s is not None or end_s is not None:
                keep = np.ones(n, dtype=bool)
                if start_s is not None:
                    keep &= t >= start_s
                if end_s is not None:
                    keep &= t <= end_s
                if not keep.all():
                    n = int(keep.sum())
                    if n == 0:
                        continue
                    arrays = {k: None if v is None else v[keep] for k, v in arrays.items()}
            yield ch.topic, n, arrays

    @staticmethod
    def _record(topic: str, arrays: dict):
        cls, _ = _RECORD_TYPES[topic]
        return cls(**{k: None if v is None else
                      np.array(v, dtype=np.uint32 if k == "counter" else np.float64)
                      for k, v in arrays.items()})

    # -- public reading API ------------------------------------------------------------------
    def iter_batches(self, topics: Iterable[str] = S.DATA_TOPICS, start_s: float | None = None,
                     end_s: float | None = None) -> Iterator[tuple[str, object]]:
        """(topic, record batch) for the given topics, in file order (time order per topic)."""
        for topic, _, arrays in self._views(topics, start_s, end_s):
            yield topic, self._record(topic, arrays)

    def iter_mems(self, start_s: float | None = None,
                  end_s: float | None = None) -> Iterator[ImuSamples]:
        """MEMS IMU increments in batches, samples with start_s <= time_s <= end_s."""
        for _, rec in self.iter_batches((S.TOPIC_MEMS,), start_s, end_s):
            yield rec

    def iter_reference(self, start_s: float | None = None,
                       end_s: float | None = None) -> Iterator[ReferenceNav]:
        """Reference navigation solutions in batches."""
        for _, rec in self.iter_batches((S.TOPIC_REFERENCE,), start_s, end_s):
            yield rec

    def iter_reference_imu(self, start_s: float | None = None,
                           end_s: float | None = None) -> Iterator[ImuSamples]:
        """Reference IMU increments in batches (nothing if the log has none)."""
        for _, rec in self.iter_batches((S.TOPIC_REFERENCE_IMU,), start_s, end_s):
            yield rec

    def iter_gnss(self, start_s: float | None = None,
                  end_s: float | None = None) -> Iterator[GnssFixes]:
        """GNSS fixes in batches (nothing if the log has none)."""
        for _, rec in self.iter_batches((S.TOPIC_GNSS,), start_s, end_s):
            yield rec

    def _capacity(self, topic: str) -> int:
        if self._stats is not None and topic in self._stats:
            return int(self._stats[topic].get("samples") or 0)
        if self._summary is None or self._summary.statistics is None:
            return 0
        total = 0
        for cid, ch in self._summary.channels.items():
            if ch.topic == topic:
                batch = int(ch.metadata.get("batch_size", "0") or 0)
                total += self._summary.statistics.channel_message_counts.get(cid, 0) * batch
        return total

    def read(self) -> CalibrationLog:
        """All data topics in one pass, each into arrays allocated once (from the statistics
        record when the file has one)."""
        cols = {topic: _Columns(layout, self._capacity(topic))
                for topic, (_, layout) in _RECORD_TYPES.items()}
        for topic, n, arrays in self._views(S.DATA_TOPICS):
            where = f"{self._src}: channel {topic}, message at t={arrays['time_s'][0]:.6f} s"
            cols[topic].append(n, arrays, where)
        records = {}
        for topic, (cls, _) in _RECORD_TYPES.items():
            if cols[topic].n:
                records[topic] = cls(**cols[topic].arrays())
        cut = "" if self.complete else " (the file is not complete: cut or unclosed)"
        for topic in S.REQUIRED_TOPICS:
            if topic not in records:
                raise LogFormatError(f"{self._src}: no samples on channel {topic} "
                                     f"({S.TOPIC_TITLES[topic]}){cut}; a calibration log needs "
                                     f"{S.TOPIC_MEMS}")
        if not any(t in records for t in S.REFERENCE_TOPICS):
            raise LogFormatError(f"{self._src}: no samples on {S.TOPIC_REFERENCE} nor on "
                                 f"{S.TOPIC_GNSS}{cut}; a calibration log needs a reference "
                                 "INS or GNSS fixes to calibrate against")
        return CalibrationLog(self.metadata, records[S.TOPIC_MEMS],
                              records.get(S.TOPIC_REFERENCE),
                              records.get(S.TOPIC_REFERENCE_IMU), records.get(S.TOPIC_GNSS))

    def channels(self) -> list[ChannelInfo]:
        """All channels with message and sample counts and time range (from the statistics
        in a closed file, else by one pass over the file)."""
        if self._channel_cache is None:
            self._channel_cache = self._channels_from_summary() or self._channels_by_scan()
        return list(self._channel_cache)

    def _info(self, ch: Channel, schema: Schema | None) -> ChannelInfo:
        known, problem = ch.topic == S.TOPIC_METADATA, None
        if ch.topic in S.TOPIC_SCHEMAS:
            try:
                known = self._codec(ch, schema) is not None
            except LogFormatError as exc:
                problem = str(exc)
        return ChannelInfo(ch.topic, schema.name if schema else "",
                           schema.encoding if schema else "", ch.message_encoding, 0,
                           None, None, None, known, problem)

    def _channels_from_summary(self) -> list[ChannelInfo] | None:
        summary = self._summary
        if summary is None or self._stats is None or summary.statistics is None:
            return None
        out = []
        for cid, ch in sorted(summary.channels.items()):
            info = self._info(ch, summary.schemas.get(ch.schema_id))
            info.messages = summary.statistics.channel_message_counts.get(cid, 0)
            stats = self._stats.get(ch.topic)
            if info.known and ch.topic in S.TOPIC_SCHEMAS:
                if stats is None or stats.get("messages") != info.messages:
                    return None  # statistics do not match the file: count by scanning
                info.samples = stats["samples"]
                info.first_time_s, info.last_time_s = stats["first_time_s"], stats["last_time_s"]
            out.append(info)
        return sorted(out, key=_topic_order)

    def _channels_by_scan(self) -> list[ChannelInfo]:
        infos: dict[int, ChannelInfo] = {}
        for ch, schema, codec, msg in self._messages(None, strict=False):
            info = infos.get(ch.id)
            if info is None:
                info = infos[ch.id] = self._info(ch, schema)
            info.messages += 1
            if codec is not None:
                try:
                    t = decode_times(codec, msg.data)
                except CdrError:
                    continue  # reported when the message is decoded (read, validate)
                if t.size == 0:
                    continue
                info.samples = (info.samples or 0) + t.size
                if info.first_time_s is None:
                    info.first_time_s = float(t[0])
                info.last_time_s = float(t[-1])
            elif ch.topic not in S.TOPIC_SCHEMAS:
                if info.first_time_s is None:
                    info.first_time_s = msg.log_time / 1e9
                info.last_time_s = msg.log_time / 1e9
        for info in infos.values():
            if info.known and info.topic in S.TOPIC_SCHEMAS and info.samples is None:
                info.samples = 0
        return sorted(infos.values(), key=_topic_order)


def _topic_order(info: ChannelInfo) -> tuple[int, str]:
    order = (*S.DATA_TOPICS, S.TOPIC_METADATA)
    return (order.index(info.topic) if info.topic in order else len(order), info.topic)


def read_log(path: str | os.PathLike) -> CalibrationLog:
    """Read a whole log (its data unchecked: memscal.io.validate.read_validated checks)."""
    with LogReader(path) as reader:
        return reader.read()
