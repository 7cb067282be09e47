"""ccisac-mcap-recover: a truncated or damaged MCAP rewritten into a complete, indexed one that rosbags and the
mcap library's indexed reader open, with every readable message; IN never touched; bad input exit 2."""

from __future__ import annotations

import hashlib
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader, breakup_chunk
from rosbags.highlevel import AnyReader

from ccisac_msgs_py import convert, mcap_io, mcap_recover, topics
from ccisac_msgs_py.types import ESI, VSI
from ros_harness import wait_for

pytestmark = pytest.mark.reliability

LIB = Path(sys.prefix) / "lib" / "ccisac_msgs_py"
N = 400  # messages per topic in the synthetic file


def _msg(topic, i: int):
    stamp = 1_000_000_000 + i * 33_333_333
    if topic is topics.VSI:
        return convert.vsi_to_msg(VSI(stamp, True, 2.3, 0.6, 0.9))
    return convert.esi_to_msg(ESI(stamp, True, 2.3, 0.6, 1.0, 150.0, 15.0))


def _write(path: Path, compression: str) -> list[tuple[str, bytes, int]]:
    """A ros2 MCAP of VSI and ESI (small chunks, a metadata record); the (topic, data, log time) written."""
    from rclpy.serialization import serialize_message

    written = []
    with mcap_io.McapWriter(path, chunk_size=2048, compression=compression) as w:
        w._writer.add_metadata("rosbag2", {"ros_distro": "jazzy"})  # what ros2 bag writes; must be kept
        for i in range(N):
            for t in (topics.VSI, topics.ESI):
                data = serialize_message(_msg(t, i))
                w.write_cdr(t, data, 5_000_000_000 + i * 1000)
                written.append((t.name, data, 5_000_000_000 + i * 1000))
    return written


def _indexed(path: Path) -> list[tuple[str, bytes, int]]:
    """The messages by the mcap library's seeking reader (it needs the summary and chunk index)."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is not None
        return [(ch.topic, m.data, m.log_time) for _s, ch, m in reader.iter_messages(log_time_order=False)]


def _rosbags_count(path: Path) -> int:
    with AnyReader([path]) as reader:
        return sum(1 for _ in reader.messages())


def _partial_count(path: Path) -> int:
    return sum(1 for _ in mcap_io.read_messages(path, allow_partial=True))


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_a_file_cut_anywhere_is_recovered_to_every_whole_message(tmp_path, compression):
    good = tmp_path / "good.mcap"
    written = _write(good, compression)
    data = good.read_bytes()
    # where each message's record ends, found by its (unique) payload: exact for uncompressed chunks
    ends = [data.find(d) + len(d) for _t, d, _lt in written] if compression == "none" else None
    with open(good, "rb") as fh:
        summary = make_reader(fh).get_summary()
    chunk0 = min(ci.chunk_start_offset for ci in summary.chunk_indexes)
    offsets = sorted({len(data) // 7, len(data) // 3, len(data) // 2 + 5, len(data) - 40, len(data) - 1,
                      chunk0 + 30,  # inside the first chunk's records
                      chunk0 + 9 + 28 + 2})  # inside the first chunk's compression string
    for ci in summary.chunk_indexes[1:4]:  # the middle of a chunk, and just after its framing
        offsets += [ci.chunk_start_offset + ci.chunk_length // 2, ci.chunk_start_offset + 5]
    for cut in offsets:
        src = tmp_path / f"cut{cut}.mcap"
        src.write_bytes(data[:cut])
        digest = hashlib.sha256(src.read_bytes()).hexdigest()
        rep = mcap_recover.recover(src)
        out = Path(rep.output)
        assert out == tmp_path / f"cut{cut}.recovered.mcap" and mcap_recover.is_complete(out)
        assert hashlib.sha256(src.read_bytes()).hexdigest() == digest  # IN untouched
        got = _indexed(out)
        assert got == written[: len(got)], cut  # the messages in order, bytes and times kept
        assert len(got) == rep.total_messages == _rosbags_count(out)
        assert len(got) == _partial_count(src) + rep.salvaged_from_cut_chunk, cut
        if ends is not None:  # every message whose record is whole before the cut, and only those
            assert len(got) == sum(e <= cut for e in ends), cut
        if cut < len(data) - 200:  # the cut is in the data section
            assert rep.lost_bytes > 0 and not rep.input_complete and rep.problems
        with open(out, "rb") as fh:
            reader = make_reader(fh)
            assert reader.get_header().profile == "ros2"
            chans = {c.topic: c for c in reader.get_summary().channels.values()}
            if got:
                assert [(m.name, m.metadata) for m in reader.iter_metadata()] == [("rosbag2", {"ros_distro": "jazzy"})]
        for t, ch in chans.items():  # the rosbag2 channel metadata is kept
            assert ch.metadata["offered_qos_profiles"] == mcap_io.offered_qos_yaml(topics.by_name(t).qos)
    if ends is not None:  # a cut in the middle of a chunk gave messages of that chunk (the partial reader: none)
        assert any(mcap_recover.recover(tmp_path / f"cut{c}.mcap", tmp_path / f"again{c}.mcap").salvaged_from_cut_chunk
                   for c in offsets)


def test_a_damaged_chunk_is_skipped_and_its_messages_counted_as_lost(tmp_path):
    good = tmp_path / "good.mcap"
    written = _write(good, "zstd")
    with open(good, "rb") as fh:
        summary = make_reader(fh).get_summary()
    ci = summary.chunk_indexes[len(summary.chunk_indexes) // 2]
    data = bytearray(good.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    data[mid:mid + 16] = bytes(b ^ 0xFF for b in data[mid:mid + 16])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rep = mcap_recover.recover(bad)
    got = _indexed(Path(rep.output))
    lost = sum(rep.lost_messages.values())
    assert lost >= 1 and len(got) + lost == len(written)
    assert set(got) <= set(written) and len(got) == _rosbags_count(Path(rep.output))
    assert any(f"byte {ci.chunk_start_offset}: chunk skipped" in p for p in rep.problems), rep.problems


def test_a_damaged_record_length_resynchronises_at_the_next_chunk(tmp_path):
    good = tmp_path / "good.mcap"
    written = _write(good, "zstd")
    with open(good, "rb") as fh:
        summary = make_reader(fh).get_summary()
    ci = summary.chunk_indexes[2]
    data = bytearray(good.read_bytes())
    data[ci.chunk_start_offset + 1:ci.chunk_start_offset + 9] = (2**62).to_bytes(8, "little")  # its length
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rep = mcap_recover.recover(bad)
    got = _indexed(Path(rep.output))
    assert any("to the next valid chunk" in p for p in rep.problems), rep.problems
    # only that chunk is lost (its messages: counted in the original file by the mcap library's stream reader)
    with open(good, "rb") as fh:
        fh.seek(ci.chunk_start_offset)
        chunk = next(iter(StreamReader(fh, skip_magic=True, emit_chunks=True).records))
    in_chunk = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
    assert len(got) == len(written) - in_chunk and set(got) <= set(written)


def test_bad_input_exits_2_with_one_line_and_in_is_never_overwritten(tmp_path):
    exe = str(LIB / "ccisac-mcap-recover")
    good = tmp_path / "g.mcap"
    _write(good, "zstd")
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"PK\x03\x04 not an mcap" * 10)
    cases = [([str(tmp_path / "missing.mcap")], "no such file"), ([str(foreign)], "not an MCAP file"),
             ([str(good), str(good)], "is the input itself"),
             ([str(good), str(tmp_path / "." / "g.mcap")], "is the input itself")]
    for args, what in cases:
        r = subprocess.run([exe, *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and what in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = subprocess.run([exe, str(good)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "recovered 800 messages" in r.stdout, r.stdout + r.stderr
    r = subprocess.run([exe, str(good)], capture_output=True, text=True, timeout=60)  # OUT exists now
    assert r.returncode == 2 and "exists" in r.stderr
    r = subprocess.run([exe, str(good), "--force", "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and '"total_messages": 800' in r.stdout


def test_a_sigkilled_recorder_is_recovered_with_what_the_partial_reader_saw(ros_context, spin, processes, tmp_path):
    from rclpy.node import Node

    out = tmp_path / "killed.mcap"
    rec = processes.start(LIB / "recorder_node", "--output", str(out), "--ros-args", "-p", "flush_period_s:=0.1")
    src = Node("test_source", context=ros_context)
    pubs = {t: src.create_publisher(t.msg_class, t.name, t.qos.to_rclpy()) for t in (topics.VSI, topics.ESI)}
    spin(src)
    assert wait_for(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()), 30.0), processes.output(rec)
    stop = threading.Event()

    def publish():  # the run goes on while the recorder is killed
        i = 0
        while not stop.is_set():
            for t, p in pubs.items():
                p.publish(_msg(t, i))
            i += 1
            stop.wait(0.005)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    try:
        assert wait_for(lambda: out.is_file() and _partial_count(out) >= 50, 60.0), processes.output(rec)
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=30)
    finally:
        stop.set()
        th.join(10.0)
    assert not mcap_recover.is_complete(out)
    with pytest.raises(Exception, match="magic|[Ee]nd"):  # what users met: rosbags refuses the file
        _rosbags_count(out)
    seen = _partial_count(out)
    rep = mcap_recover.recover(out)
    recovered = Path(rep.output)
    assert mcap_recover.is_complete(recovered)
    n_indexed = len(_indexed(recovered))
    assert n_indexed == _rosbags_count(recovered) == rep.total_messages == seen + rep.salvaged_from_cut_chunk
    assert rep.messages.get(topics.VSI.name, 0) >= 1 and rep.messages.get(topics.ESI.name, 0) >= 1
