"""stereowide-bag process killed and resumed, and damaged or hostile input bags: the output holds
every pair once, in stamp order, identical to an uninterrupted run; damage is named, exit code 2,
and the frames before it are kept."""

import os
import random
import resource
import shutil
import signal
import struct
import subprocess
import sys
import time

import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader, Writer
from sensor_msgs.msg import Image
from std_msgs.msg import String
from stereo_msgs.msg import DisparityImage

from stereowide_ros.cli.bag import main
from stereowide_ros.bag.io import BAG_VERSION, STORAGES, bag_qos, typestore
from stereowide_ros.bag.salvage import SalvageReader
from stereowide_ros.bag.synthetic import write_synthetic_bag

TOPIC = "/stereo/disparity"
LEFT = "/stereo/left/image_rect"


def _cmd(inp, out, weights, *extra):
    return [
        sys.executable,
        "-m",
        "stereowide_ros.bag",
        "process",
        str(inp),
        str(out),
        "--weights",
        weights,
        "--no-compile",
        "--max-disparity",
        "16",
        "--no-progress",
        "--depth",
        *extra,
    ]


def _run(cmd, **kw):
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kw)


def _outputs(path):
    """(topic, bag time, header stamp, raw) of every message, as rosbags reads the bag."""
    with Reader(path) as r:
        out = []
        for c, ts, raw in r.messages():
            out.append((c.topic, ts, bytes(raw)))
    return out


def _written(out) -> int:
    """Disparities an unfinished output holds so far (the salvage reader, as --resume reads)."""
    try:
        with SalvageReader(out) as r:
            return sum(1 for c, _, _ in r.messages() if c.topic == TOPIC)
    except (OSError, FileNotFoundError):
        return 0


def _payloads(path):
    """(topic, bag time, the message's image bytes and fields) of every message: what must be
    identical (the CDR bytes themselves differ between two identical runs)."""
    out = []
    for topic, ts, raw in _outputs(path):
        if topic == TOPIC:
            m = deserialize_message(raw, DisparityImage)
            fields = (m.header, m.f, m.t, m.min_disparity, m.max_disparity, m.delta_d)
            out.append((topic, ts, bytes(m.image.data), fields))
        else:
            m = deserialize_message(raw, Image)
            out.append((topic, ts, bytes(m.data), m.header))
    return out


def _disparities(path):
    return [(ts, raw) for topic, ts, raw in _outputs(path) if topic == TOPIC]


# kill points per storage: CI runs one of each; STEREOWIDE_RESUME_CYCLES=3 gives the 6 runs of
# docs/reliability.md
@pytest.mark.parametrize("cycle", range(int(os.environ.get("STEREOWIDE_RESUME_CYCLES", "1"))))
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_killed_run_resumes_to_identical_output(tmp_path, weights, storage, cycle):
    bag = write_synthetic_bag(tmp_path / "in", 30, storage=storage)
    ref = tmp_path / "ref"
    t0 = time.monotonic()
    assert _run(_cmd(bag.path, ref, weights)).returncode == 0
    took = time.monotonic() - t0
    want = _outputs(ref)
    assert len(_disparities(ref)) == 30
    out = tmp_path / "out"
    proc = subprocess.Popen(_cmd(bag.path, out, weights), stderr=subprocess.DEVNULL)
    # kill at a random point after a random number of pairs were written (seeded)
    rnd = random.Random(f"{storage}-{cycle}")
    n_kill = rnd.randint(2, 20)
    end = time.monotonic() + 2 * took
    while proc.poll() is None and time.monotonic() < end and _written(out) < n_kill:
        time.sleep(0.05)
    time.sleep(rnd.uniform(0.0, 0.2))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if proc.returncode == 0:
        pytest.skip("the run finished before the kill (machine too fast for this bag)")
    assert out.exists()
    refused = _run(_cmd(bag.path, out, weights))
    assert refused.returncode == 2
    assert "interrupted run" in refused.stderr and "--resume" in refused.stderr
    assert refused.stderr.count("\n") == 1
    # another setting: refused, the partial output untouched
    other = _run(_cmd(bag.path, out, weights, "--resume", "--max-disparity", "8"))
    assert other.returncode == 2 and "max_disparity" in other.stderr, other.stderr
    done = _run(_cmd(bag.path, out, weights, "--resume"))
    assert done.returncode == 0, done.stderr
    assert "resumed:" in done.stdout
    got = _outputs(out)
    assert [(t, ts) for t, ts, _ in got] == [(t, ts) for t, ts, _ in want]  # once, in order
    assert _payloads(out) == _payloads(ref)  # identical to the uninterrupted run's
    stamps = [ts for ts, _ in _disparities(out)]
    assert stamps == sorted(stamps) and len(set(stamps)) == 30
    for _, raw in _disparities(out):
        deserialize_message(raw, DisparityImage)  # no partial message
    assert not (out / "stereowide-process.json").exists()
    assert not out.with_name("out.interrupted").exists()
    again = _run(_cmd(bag.path, out, weights, "--resume"))
    assert again.returncode == 2 and "complete" in again.stderr


def _rewrite(src, dst, storage, change):
    """A copy of bag ``src`` where ``change(topic, index, msg_raw)`` returns the messages to write
    instead of the i-th message of a topic: a list of (connection key, raw)."""
    ts_store = typestore()
    qos = [bag_qos(reliable=True, depth=10)]
    with Reader(src) as r, Writer(dst, version=BAG_VERSION, storage_plugin=STORAGES[storage]) as w:
        conns = {
            c.topic: w.add_connection(
                c.topic, c.msgtype, typestore=ts_store, offered_qos_profiles=qos
            )
            for c in r.connections
        }
        conns["foreign"] = w.add_connection(
            LEFT, "std_msgs/msg/String", typestore=ts_store, offered_qos_profiles=qos
        )
        seen = {}
        for c, ts, raw in r.messages():
            i = seen[c.topic] = seen.get(c.topic, -1) + 1
            for key, data in change(c.topic, i, bytes(raw)) or [(c.topic, bytes(raw))]:
                w.write(conns[key], ts, data)


def _left_at(k, make):
    def change(topic, i, raw):
        if topic == LEFT and i == k:
            return make(deserialize_message(raw, Image))
        return None

    return change


def _zero(m):
    m.height = m.width = m.step = 0
    m.data = []
    return [(LEFT, serialize_message(m))]


def _huge(m):
    m.height, m.width, m.step = 65536, 65536, 65536  # declares 4 GiB, holds a few kB
    return [(LEFT, serialize_message(m))]


def _foreign(m):
    return [("foreign", serialize_message(String(data="not an image")))]


def _garbage(m):
    return [(LEFT, serialize_message(m)[:40])]  # an Image cut inside its data


@pytest.mark.parametrize(
    "case,expect",
    [
        ("zero", "pair 4 (stamp 1000000000300000000 ns)"),  # named by place and stamp
        ("huge", "pair 4 (stamp 1000000000300000000 ns)"),
        ("foreign", "std_msgs/msg/String"),
        ("garbage", "not a readable"),
        ("truncated_sqlite3", "cut short"),
        ("truncated_mcap", "cut short at byte offset"),
    ],
)
def test_damaged_input_is_named_and_frames_before_kept(tmp_path, weights, capsys, case, expect):
    storage = "mcap" if case.endswith("mcap") else "sqlite3"
    bag = write_synthetic_bag(tmp_path / "in", 8, storage=storage, height=120, width=160)
    src = tmp_path / "bad"
    if case.startswith("truncated"):
        shutil.copytree(bag.path, src)
        f = next(p for p in src.iterdir() if p.suffix in (".db3", ".mcap"))
        with open(f, "r+b") as fh:
            fh.truncate(int(f.stat().st_size * 0.6))
    else:
        make = {"zero": _zero, "huge": _huge, "foreign": _foreign, "garbage": _garbage}[case]
        _rewrite(bag.path, src, storage, _left_at(3, make))
    out = tmp_path / "out"
    code = main(_cmd(src, out, weights)[3:])  # in-process: no interpreter start per case
    text = capsys.readouterr().err
    assert code == 2, text
    assert text.count("\n") == 1 and expect in text, text
    got = [deserialize_message(raw, DisparityImage) for _, raw in _disparities(out)]
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in got]
    assert stamps[:3] == bag.stamps_ns[:3]  # every frame before the damage processed and kept
    if not case.startswith("truncated"):
        assert len(got) == 7  # the bad frame refused, the others computed


def test_an_unreadable_first_image_is_skipped_like_any_other(tmp_path, weights, capsys):
    """The first image decides the bag's encoding: an unreadable one there is skipped (and
    named) as it would be later, the encoding is read from the next; a topic with no readable
    image at all is refused by name."""
    bag = write_synthetic_bag(tmp_path / "in", 4, height=120, width=160)
    src, out = tmp_path / "bad", tmp_path / "out"
    _rewrite(bag.path, src, "sqlite3", _left_at(0, _garbage))
    code = main(_cmd(src, out, weights)[3:])
    text = capsys.readouterr().err
    assert code == 2 and "not a readable" in text and "Traceback" not in text, text
    got = [deserialize_message(raw, DisparityImage) for _, raw in _disparities(out)]
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in got] == bag.stamps_ns[1:]
    every = tmp_path / "all_bad"
    _rewrite(
        bag.path,
        every,
        "sqlite3",
        lambda topic, i, raw: _garbage(deserialize_message(raw, Image)) if topic == LEFT else None,
    )
    code = main(_cmd(every, tmp_path / "out2", weights)[3:])
    text = capsys.readouterr().err
    assert code == 2 and f"topic {LEFT} has no readable message" in text, text


def test_full_disk_keeps_pairs_and_resumes(tmp_path, weights):
    """A write that fails (a file size limit: no tmpfs mount needed) -> exit 2 naming the pair,
    the pairs before it kept; --resume after the space is back finishes the bag."""
    bag = write_synthetic_bag(tmp_path / "in", 12, height=120, width=160)
    ref = tmp_path / "ref"
    assert _run(_cmd(bag.path, ref, weights)).returncode == 0
    size = sum(p.stat().st_size for p in ref.iterdir())
    out = tmp_path / "out"

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG)
        resource.setrlimit(resource.RLIMIT_FSIZE, (size // 2, size // 2))

    r = _run(_cmd(bag.path, out, weights), preexec_fn=limit)
    assert r.returncode == 2, r.stderr
    assert "cannot write" in r.stderr and "--resume" in r.stderr and "pair" in r.stderr
    assert r.stderr.count("\n") == 1
    done = _run(_cmd(bag.path, out, weights, "--resume"))
    assert done.returncode == 0, done.stderr
    assert _payloads(out) == _payloads(ref)


def test_a_png_folder_that_cannot_be_made_stops_before_any_pair(tmp_path, weights, capsys):
    bag = write_synthetic_bag(tmp_path / "in", 2, height=48, width=64)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    out = tmp_path / "out"
    code = main(_cmd(bag.path, out, weights, "--png-dir", str(blocker / "png"))[3:])
    text = capsys.readouterr().err
    assert code == 2 and "cannot create the PNG folder" in text and text.count("\n") == 1, text
    assert not out.exists()


def test_a_failed_png_keeps_the_pairs_and_resume_writes_it(tmp_path, weights, capsys, monkeypatch):
    """A PNG that cannot be written (a full disk) is a write failure like the bag's own: the
    pairs before it stay, and --resume writes the bag and the pictures that are missing."""
    from stereowide_ros.bag import process

    bag = write_synthetic_bag(tmp_path / "in", 5, height=48, width=64)
    ref, out = tmp_path / "ref", tmp_path / "out"
    assert main(_cmd(bag.path, ref, weights, "--png-dir", str(tmp_path / "ref_png"))[3:]) == 0
    real, calls = process.save_png, []

    def third_fails(path, rgb):
        calls.append(path)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        real(path, rgb)

    monkeypatch.setattr(process, "save_png", third_fails)
    png = tmp_path / "png"
    capsys.readouterr()
    assert main(_cmd(bag.path, out, weights, "--png-dir", str(png))[3:]) == 2
    text = capsys.readouterr().err
    assert "cannot write" in text and "No space left" in text and "--resume" in text, text
    assert _written(out) == 2 and len(list(png.glob("*.png"))) == 2
    monkeypatch.setattr(process, "save_png", real)
    assert main(_cmd(bag.path, out, weights, "--png-dir", str(png), "--resume")[3:]) == 0
    assert _payloads(out) == _payloads(ref)
    names = sorted(p.name for p in png.glob("*.png"))
    assert len(names) == 5
    assert names == sorted(p.name for p in (tmp_path / "ref_png").glob("*.png"))


def _recompressed_mcap(raw: bytes, compression: str, compress) -> bytes:
    """``raw`` (an MCAP file) with every chunk's records compressed as ``compression``, cut short
    right after the last chunk: no index or summary, so only the salvage reader reads it."""
    from stereowide_ros.bag import salvage

    out, pos, last_chunk_end = bytearray(raw[:8]), 8, None
    while pos < len(raw) - 8:
        op, body, end = salvage._record(raw, pos)
        if op == salvage._CHUNK:
            head = body[:28]  # start / end time, uncompressed size, crc (0: not checked)
            (clen,) = struct.unpack_from("<I", body, 28)
            (n,) = struct.unpack_from("<Q", body, 32 + clen)
            data = compress(body[40 + clen : 40 + clen + n])
            name = compression.encode()
            body = head + struct.pack("<I", len(name)) + name + struct.pack("<Q", len(data)) + data
            out += bytes([op]) + struct.pack("<Q", len(body)) + body
            last_chunk_end = len(out)
        else:
            out += raw[pos:end]
        pos = end
    assert last_chunk_end is not None, "the writer wrote no chunk"
    return bytes(out[:last_chunk_end])


@pytest.mark.parametrize("compression", ["zstd", "lz4", "brotli"])
def test_salvage_reads_compressed_mcap_chunks(tmp_path, compression):
    """rosbag2's mcap plugin compresses its chunks (zstd by default): a damaged recording's
    complete chunks are read whatever they are compressed with; an unknown compression is named
    as the damage, not a crash."""
    import lz4.frame

    if sys.version_info >= (3, 14):
        from compression import zstd
    else:
        from backports import zstd

    bag = write_synthetic_bag(tmp_path / "in", 3, storage="mcap", height=24, width=32)
    f = next(p for p in bag.path.iterdir() if p.suffix == ".mcap")
    with SalvageReader(f) as plain:
        want = [(c.topic, ts, raw) for c, ts, raw in plain.messages()]
    assert len(want) == 12  # 3 pairs: 2 images + 2 camera_info each
    compress = {"zstd": zstd.compress, "lz4": lz4.frame.compress, "brotli": lambda b: b[::-1]}
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(_recompressed_mcap(f.read_bytes(), compression, compress[compression]))
    if compression == "brotli":  # the one chunk holds the channels too: nothing to read
        with pytest.raises(OSError, match="chunk compression 'brotli' is not supported"):
            SalvageReader(cut).open()
        return
    with SalvageReader(cut) as r:
        got = [(c.topic, ts, raw) for c, ts, raw in r.messages()]
        assert got == want and r.damage is None, r.damage
