"""``ccisac-mcap-recover IN [OUT]``: rewrite a truncated or damaged MCAP into a complete, indexed one.

A writer that dies (SIGKILL, the OOM killer, a power cut, a full disk) leaves an MCAP without its
summary, index and footer, often with a last chunk cut short; readers that need the index (rosbags'
``AnyReader``: "File end magic is invalid", the ``mcap`` library's seeking reader) refuse it. This tool
reads ``IN`` record by record, as the ``mcap`` library's records parse them, and writes every message it
can read to ``OUT`` with the ``mcap`` library's writer (chunked, zstd, with summary, statistics, chunk
and message indexes): the header's profile and library, every schema and channel (metadata included),
the messages with their log and publish times and sequence numbers, file metadata and attachments.
Schema and channel ids are renumbered by the writer (first use order); topics and names are kept.

What is read (docs/reliability.md, "Recovering a recording"):

* every complete record of the data section; a chunk whose CRC or decompression fails is skipped (its
  messages are counted as lost per topic from the message indexes that follow it, when they are intact);
* a chunk cut by the end of the file: the messages in the part that is there (the stream is
  decompressed as far as it goes; each record inside must be whole);
* a record whose length runs past the end of the file in the middle of it (a damaged length field):
  the reader looks for the next chunk that parses and passes its CRC, and goes on from there;
* the summary section after ``DataEnd`` is not read: the writer builds a new one.

Lost: ``lost_bytes`` is every byte of the data section that went into no recovered record (the cut
tail, skipped chunks, a gap before a resynchronisation); ``lost_messages`` per topic counts the
messages of skipped chunks that their indexes name. Messages of the cut part of a last chunk cannot be
counted (their index was never written). ``IN`` is only read; ``OUT`` (default ``IN`` with
``.recovered.mcap`` in place of ``.mcap``) is written to a temporary file and renamed, and must not be
``IN`` nor (without ``--force``) exist. Bad input (no such file, not an MCAP, OUT is IN) exits 2 with a
one-line error.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
import sys
import zlib
from collections import Counter
from dataclasses import asdict, dataclass, field
from io import BytesIO
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, DataEnd, Header, Message, MessageIndex, Metadata, Schema
from mcap.writer import CompressionType, Writer

from . import cli

#: The MCAP magic (MCAP specification, "Magic"): the first and last 8 bytes of a file.
MAGIC = b"\x89MCAP0\r\n"
#: Bytes of a record's framing: opcode (1) and length (8).
RECORD_HEADER = 9
#: Footer record (opcode 1, length 8, summary start 8, summary offset start 8, summary CRC 4) plus the magic.
FOOTER_TAIL = RECORD_HEADER + 20 + len(MAGIC)
#: Fixed part of a chunk record's body before its compression string: start/end times, sizes, CRC.
CHUNK_FIXED = 8 + 8 + 8 + 4
#: Decompression is fed this many bytes at a time, so a stream that fails keeps what came before.
FEED_BYTES = 64 * 1024
#: Chunk size [bytes] of the recovered file (the mcap library's default).
OUT_CHUNK_BYTES = 1024 * 1024
#: What a resynchronisation looks for: a chunk record's compression string (length-prefixed).
_RESYNC_ANCHORS = (b"\x04\x00\x00\x00zstd", b"\x03\x00\x00\x00lz4")


class RecoverError(ValueError):
    """Input that cannot be recovered at all (no such file, not an MCAP, OUT is IN): a one-line message."""


@dataclass
class RecoveryReport:
    """What :func:`recover` read, wrote and lost. Bytes [B]; messages per topic."""

    input: str
    output: str
    input_bytes: int = 0
    #: The input had its footer and end magic (a complete file, rewritten all the same).
    input_complete: bool = False
    #: Bytes of the data section (from the magic to ``DataEnd``, or to the end of the file) in no recovered record.
    lost_bytes: int = 0
    messages: dict[str, int] = field(default_factory=dict)
    #: Messages of skipped chunks, per topic (from their message indexes); the cut part of a last chunk is not counted.
    lost_messages: dict[str, int] = field(default_factory=dict)
    #: Messages taken from the readable part of a chunk cut by the end of the file (included in ``messages``).
    salvaged_from_cut_chunk: int = 0
    schemas: int = 0
    channels: int = 0
    metadata: int = 0
    attachments: int = 0
    #: One line per problem met: byte offset and what was wrong.
    problems: list[str] = field(default_factory=list)

    @property
    def total_messages(self) -> int:
        return sum(self.messages.values())

    def to_dict(self) -> dict:
        return {**asdict(self), "total_messages": self.total_messages}

    def text(self) -> str:
        """The report for a terminal: a few lines."""
        state = "complete" if self.input_complete else "incomplete (no footer or summary)"
        lines = [
            f"{self.input} ({self.input_bytes} bytes, {state}) -> {self.output}",
            f"recovered {self.total_messages} messages, {self.schemas} schemas, {self.channels} channels, "
            f"{self.metadata} metadata, {self.attachments} attachments; "
            f"lost {self.lost_bytes} bytes of the data section",
        ]
        for topic in sorted(set(self.messages) | set(self.lost_messages)):
            lost = self.lost_messages.get(topic, 0)
            lines.append(f"  {topic}: {self.messages.get(topic, 0)}" + (f" (lost {lost})" if lost else ""))
        if self.salvaged_from_cut_chunk:
            lines.append(f"{self.salvaged_from_cut_chunk} of them from the readable part of a chunk cut by the end "
                         "of the file (the rest of that chunk cannot be counted)")
        lines += [f"problem: {p}" for p in self.problems]
        return "\n".join(lines)


def default_output(path: str | Path) -> Path:
    """``x.mcap`` -> ``x.recovered.mcap`` (any other name: ``.recovered.mcap`` appended)."""
    path = Path(path)
    stem = path.name[: -len(".mcap")] if path.name.endswith(".mcap") else path.name
    return path.with_name(f"{stem}.recovered.mcap")


def is_complete(path: str | Path) -> bool:
    """Whether ``path`` is a finished MCAP: both magics, a footer, and a summary the ``mcap`` library's
    seeking reader reads (what index-needing readers require)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size < len(MAGIC) + FOOTER_TAIL or fh.read(len(MAGIC)) != MAGIC:
                return False
            fh.seek(size - FOOTER_TAIL)
            tail = fh.read(FOOTER_TAIL)
            if tail[0] != Opcode.FOOTER or tail[-len(MAGIC):] != MAGIC:
                return False
            fh.seek(0)
            return make_reader(fh).get_summary() is not None
    except Exception:  # noqa: BLE001 - any failure to read the summary means: not complete
        return False


def _stream(data) -> ReadDataStream:
    return ReadDataStream(BytesIO(bytes(data)))


def _decompress_prefix(compression: str, data: bytes) -> tuple[bytes, str]:
    """As much of a chunk's records as ``data`` (maybe cut short, maybe damaged) decompresses to, and the
    error that stopped it ('' if none)."""
    if compression == "":
        return bytes(data), ""
    if compression == "zstd":
        import zstandard

        dec = zstandard.ZstdDecompressor().decompressobj()
        errors: tuple = (zstandard.ZstdError,)
    elif compression == "lz4":
        import lz4.frame

        dec = lz4.frame.LZ4FrameDecompressor()
        errors = (RuntimeError, ValueError)
    else:
        return b"", f"unknown compression {compression!r}"
    out = []
    for i in range(0, len(data), FEED_BYTES):
        try:
            out.append(dec.decompress(bytes(data[i:i + FEED_BYTES])))
        except errors as exc:
            return b"".join(out), f"{compression}: {exc}"
    return b"".join(out), ""


def _inner_records(data: bytes) -> tuple[list, str]:
    """The schema, channel and message records in a chunk's decompressed records (whole records only), and
    why it stopped early ('' if it reached the end)."""
    records, pos, n = [], 0, len(data)
    while pos < n:
        if pos + RECORD_HEADER > n:
            return records, f"record cut at chunk byte {pos}"
        opcode, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        body_start = pos + RECORD_HEADER
        if body_start + length > n:
            return records, f"record cut at chunk byte {pos}"
        body = data[body_start:body_start + length]
        try:
            if opcode == Opcode.MESSAGE:
                records.append(Message.read(_stream(body), length))
            elif opcode == Opcode.SCHEMA:
                records.append(Schema.read(_stream(body)))
            elif opcode == Opcode.CHANNEL:
                records.append(Channel.read(_stream(body)))
        except (struct.error, UnicodeDecodeError, ValueError) as exc:
            return records, f"unreadable record at chunk byte {pos}: {exc}"
        pos = body_start + length
    return records, ""


def _partial_chunk(body) -> tuple[str, bytes]:
    """Compression and the records' bytes that are there, of a chunk record's body cut short."""
    if len(body) < CHUNK_FIXED + 4:
        return "", b""
    clen = struct.unpack_from("<I", body, CHUNK_FIXED)[0]
    start = CHUNK_FIXED + 4 + clen + 8
    if clen > 16 or len(body) < start:
        return "", b""
    return str(bytes(body[CHUNK_FIXED + 4:CHUNK_FIXED + 4 + clen]), "utf-8", errors="replace"), bytes(body[start:])


class _Rewriter:
    """The output writer and the id maps (input schema/channel id -> output id)."""

    def __init__(self, fh, report: RecoveryReport):
        self.writer = Writer(fh, chunk_size=OUT_CHUNK_BYTES, compression=CompressionType.ZSTD)
        self.report = report
        self.started = False
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._schema_out: dict[int, int] = {}
        self._channel_out: dict[int, int] = {}
        self.counts: Counter = Counter()
        self.unknown_channel: Counter = Counter()

    def start(self, profile: str, library: str) -> None:
        if not self.started:
            self.writer.start(profile=profile, library=library)
            self.started = True

    def add(self, rec) -> None:
        if isinstance(rec, Schema):
            self.schemas.setdefault(rec.id, rec)
        elif isinstance(rec, Channel):
            self.channels.setdefault(rec.id, rec)
        elif isinstance(rec, Message):
            cid = self._channel(rec.channel_id)
            if cid is None:
                self.unknown_channel[rec.channel_id] += 1
                return
            self.writer.add_message(channel_id=cid, log_time=rec.log_time, data=rec.data,
                                    publish_time=rec.publish_time, sequence=rec.sequence)
            self.counts[self.channels[rec.channel_id].topic] += 1

    def _channel(self, in_id: int) -> int | None:
        out = self._channel_out.get(in_id)
        if out is not None:
            return out
        ch = self.channels.get(in_id)
        if ch is None:
            return None
        sid = 0
        if ch.schema_id != 0:
            sid = self._schema_out.get(ch.schema_id, 0)
            schema = self.schemas.get(ch.schema_id)
            if not sid and schema is not None:
                sid = self.writer.register_schema(name=schema.name, encoding=schema.encoding, data=schema.data)
                self._schema_out[ch.schema_id] = sid
            elif not sid:
                self.report.problems.append(f"channel {ch.topic!r}: its schema {ch.schema_id} is lost; "
                                            "written without a schema")
        out = self.writer.register_channel(topic=ch.topic, message_encoding=ch.message_encoding, schema_id=sid,
                                           metadata=dict(ch.metadata))
        self._channel_out[in_id] = out
        return out

    def finish(self) -> None:
        for in_id in self.channels:  # channels without messages too: every readable channel is kept
            self._channel(in_id)
        self.writer.finish()
        self.report.schemas = len(self._schema_out)
        self.report.channels = len(self._channel_out)
        self.report.messages = dict(sorted(self.counts.items()))


def _chunk_ok(mm, pos: int, size: int) -> bool:
    """Whether a whole chunk record that parses, decompresses and passes its CRC starts at ``pos``."""
    if pos < 0 or pos + RECORD_HEADER > size or mm[pos] != Opcode.CHUNK:
        return False
    length = struct.unpack_from("<Q", mm, pos + 1)[0]
    if pos + RECORD_HEADER + length > size:
        return False
    try:
        chunk = Chunk.read(_stream(mm[pos + RECORD_HEADER:pos + RECORD_HEADER + length]))
    except (struct.error, UnicodeDecodeError, ValueError):
        return False
    data, err = _decompress_prefix(chunk.compression, chunk.data)
    return not err and len(data) == chunk.uncompressed_size and (
        chunk.uncompressed_crc == 0 or zlib.crc32(data) == chunk.uncompressed_crc)


def _resync(mm, start: int, size: int) -> int | None:
    """Offset of the next valid chunk record after ``start`` (found by its compression string), or None."""
    best = None
    for anchor in _RESYNC_ANCHORS:
        at = start
        while True:
            at = mm.find(anchor, at)
            if at < 0:
                break
            pos = at - RECORD_HEADER - CHUNK_FIXED
            if pos > start and _chunk_ok(mm, pos, size):
                best = pos if best is None else min(best, pos)
                break
            at += 1
    return best


def recover(in_path: str | Path, out_path: str | Path | None = None, *, force: bool = False) -> RecoveryReport:
    """Rewrite ``in_path`` into a complete, indexed MCAP at ``out_path`` (default :func:`default_output`);
    return the :class:`RecoveryReport`. :class:`RecoverError` for input that cannot be recovered at all."""
    in_path = Path(in_path)
    out_path = default_output(in_path) if out_path is None else Path(out_path)
    if not in_path.is_file():
        raise RecoverError(f"{in_path}: no such file")
    if out_path.resolve() == in_path.resolve() or (out_path.exists() and os.path.samefile(out_path, in_path)):
        raise RecoverError(f"{out_path}: is the input itself; expected another OUT (IN is never overwritten)")
    if out_path.exists() and not force:
        raise RecoverError(f"{out_path}: exists; expected a new OUT (or --force)")
    report = RecoveryReport(input=str(in_path), output=str(out_path))
    with open(in_path, "rb") as fin:
        size = os.fstat(fin.fileno()).st_size
        report.input_bytes = size
        if size < len(MAGIC) or fin.read(len(MAGIC)) != MAGIC:
            raise RecoverError(f"{in_path}: not an MCAP file (expected the MCAP magic {MAGIC!r} at byte 0)")
        report.input_complete = is_complete(in_path)
        out_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = out_path.with_name(out_path.name + ".partial")
        try:  # the output appears whole under its name, or not at all (a full disk: OSError, nothing left behind)
            with mmap.mmap(fin.fileno(), 0, access=mmap.ACCESS_READ) as mm, open(tmp, "wb") as fout:
                rw = _Rewriter(fout, report)
                _scan(mm, size, rw, report)
                rw.start("", "")  # a file whose header is lost: an empty profile
                rw.finish()
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        for cid, n in rw.unknown_channel.items():
            report.problems.append(f"{n} messages on channel {cid}, whose channel record is lost: not written")
        os.replace(tmp, out_path)
    return report


def _scan(mm, size: int, rw: _Rewriter, report: RecoveryReport) -> None:
    """Read the data section of ``mm`` record by record into ``rw``; losses into ``report``."""
    lost: Counter = Counter()
    try:
        _scan_records(mm, size, rw, report, lost)
    finally:
        report.lost_messages = {t: n for t, n in sorted(lost.items()) if n}


#: The record kinds of an MCAP file (MCAP specification, "Records"); anything else means damage here.
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)


def _scan_records(mm, size: int, rw: _Rewriter, report: RecoveryReport, lost: Counter) -> None:
    pos = len(MAGIC)
    skipped_chunk = False  # message indexes that follow a skipped chunk count its messages
    while pos < size:
        if pos + RECORD_HEADER > size:
            report.problems.append(f"byte {pos}: file ends inside a record's framing ({size - pos} bytes)")
            report.lost_bytes += size - pos
            break
        opcode, length = mm[pos], struct.unpack_from("<Q", mm, pos + 1)[0]
        end = pos + RECORD_HEADER + length
        if opcode not in _KNOWN_OPCODES:
            nxt = _resync(mm, pos + 1, size)
            skip_to = size if nxt is None else nxt
            report.problems.append(f"byte {pos}: no MCAP record here (opcode {opcode:#04x}); {skip_to - pos} bytes "
                                   + ("skipped to the next valid chunk at byte " + str(nxt) if nxt is not None
                                      else "to the end of the file skipped (no valid chunk after it)"))
            report.lost_bytes += skip_to - pos
            pos = skip_to
            continue
        if end > size:
            body = mm[pos + RECORD_HEADER:size]
            nxt = _resync(mm, pos + 1, size)
            if nxt is not None:  # a damaged length in the middle of the file: go on at the next valid chunk
                report.problems.append(f"byte {pos}: record length {length} runs past the end of the file; "
                                       f"{nxt - pos} bytes skipped to the next valid chunk at byte {nxt}")
                report.lost_bytes += nxt - pos
                pos = nxt
                continue
            if opcode == Opcode.CHUNK:  # the last chunk, cut by the end of the file
                compression, data = _partial_chunk(body)
                records, _err = _inner_records(_decompress_prefix(compression, data)[0])
                n_msgs = sum(isinstance(r, Message) for r in records)
                before = rw.counts.total()
                for r in records:
                    rw.add(r)
                report.salvaged_from_cut_chunk = rw.counts.total() - before
                report.problems.append(f"byte {pos}: chunk cut by the end of the file ({size - pos - RECORD_HEADER} "
                                       f"of {length} bytes); {n_msgs} whole messages in its readable part")
            else:
                report.problems.append(f"byte {pos}: record (opcode {opcode:#04x}) cut by the end of the file "
                                       f"({size - pos - RECORD_HEADER} of {length} bytes)")
            report.lost_bytes += size - pos
            break
        body = mm[pos + RECORD_HEADER:end]
        try:
            if opcode == Opcode.HEADER:
                h = Header.read(_stream(body))
                rw.start(h.profile, h.library)
            elif opcode == Opcode.DATA_END:
                DataEnd.read(_stream(body))
                return  # the summary section follows: the writer makes a new one
            elif opcode == Opcode.FOOTER:
                return
            else:
                rw.start("", "")  # no header record: an empty profile
                skipped_chunk = _record(opcode, length, body, pos, rw, report, lost, skipped_chunk)
        except (struct.error, UnicodeDecodeError, ValueError) as exc:
            report.problems.append(f"byte {pos}: unreadable record (opcode {opcode:#04x}): {exc}; skipped")
            report.lost_bytes += end - pos
        pos = end


def _record(opcode: int, length: int, body, pos: int, rw: _Rewriter, report: RecoveryReport, lost: Counter,
            skipped_chunk: bool) -> bool:
    """One whole top-level record of the data section; returns whether the last chunk was skipped."""
    if opcode == Opcode.CHUNK:
        chunk = Chunk.read(_stream(body))
        data, err = _decompress_prefix(chunk.compression, chunk.data)
        if not err and len(data) != chunk.uncompressed_size:
            err = f"decompressed to {len(data)} bytes, expected {chunk.uncompressed_size}"
        if not err and chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
            err = "CRC mismatch"
        if err:
            report.problems.append(f"byte {pos}: chunk skipped ({err})")
            report.lost_bytes += RECORD_HEADER + length
            return True
        records, err = _inner_records(data)
        for r in records:
            rw.add(r)
        if err:
            report.problems.append(f"byte {pos}: chunk: {err}; the rest of it skipped")
        return False
    if opcode == Opcode.MESSAGE_INDEX:
        if skipped_chunk:
            idx = MessageIndex.read(_stream(body))
            ch = rw.channels.get(idx.channel_id)
            lost[ch.topic if ch is not None else f"channel {idx.channel_id}"] += len(idx.records)
        return skipped_chunk
    if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):  # unchunked records
        rec = {Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read}.get(opcode)
        rw.add(rec(_stream(body)) if rec else Message.read(_stream(body), length))
    elif opcode == Opcode.METADATA:
        m = Metadata.read(_stream(body))
        rw.writer.add_metadata(m.name, dict(m.metadata))
        report.metadata += 1
    elif opcode == Opcode.ATTACHMENT:
        a = Attachment.read(_stream(body))
        rw.writer.add_attachment(create_time=a.create_time, log_time=a.log_time, name=a.name,
                                 media_type=a.media_type, data=a.data)
        report.attachments += 1
    return False  # indexes of the data section, unknown records: rebuilt or not needed


def main(argv: list[str] | None = None) -> int:
    parser = cli.ArgumentParser(
        prog="ccisac-mcap-recover",
        description="Rewrite a truncated or damaged MCAP into a complete, indexed one with every message that "
        "can be read, and report what was lost. IN is never overwritten.",
    )
    parser.add_argument("input", metavar="IN", type=Path, help="the MCAP file to recover (only read)")
    parser.add_argument("output", metavar="OUT", type=Path, nargs="?",
                        help="the recovered file (default: IN with .recovered.mcap in place of .mcap)")
    parser.add_argument("--force", action="store_true", help="replace OUT if it exists (never IN)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    args = parser.parse_args(argv)
    try:
        report = recover(args.input, args.output, force=args.force)
    except (RecoverError, OSError) as exc:
        print(f"ccisac-mcap-recover: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report.to_dict(), indent=2) if args.json else report.text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
