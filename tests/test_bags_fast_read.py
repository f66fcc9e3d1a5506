"""bag_reestimate.fast_mcap_source: the same (connection, log time, bytes) in the same order as
rosbags' own reader, on every kind of bag the tools write (the sample bag: zstd chunks, all
topics; uncompressed and compressed mcap with several chunks, equal and decreasing log times;
a topic subset); sqlite3 bags keep rosbags' path. No DDS: fast."""
from __future__ import annotations

import random
from pathlib import Path

import pytest

from flexobs_estimator import bag_common as bc
from flexobs_estimator import bag_types as bt
from flexobs_estimator.bag_reestimate import INPUT_TOPICS, fast_mcap_source

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "bags" / "semicircle_3s"
TOPICS = {"/a": "std_msgs/msg/String", "/b": "std_msgs/msg/String", "/c": "std_msgs/msg/String"}


def read(bag: Path, topics, fast: bool):
    with bc.BagReader(bag) as reader:
        used = fast_mcap_source(reader) if fast else False
        return used, [(c.topic, c.id, c.msgtype, ts, bytes(raw))
                      for c, ts, raw in reader.messages(topics)]


def make(path: Path, storage="mcap", compress=False, n=12000, back=True) -> Path:
    """~2.5 MB of String messages: several 1 MiB chunks; log times repeat and jump back, so
    that chunks overlap in time (``back``; else increasing: the reader's no-merge path)."""
    store = bt.typestore()
    rng = random.Random(1)
    bag = bc.AtomicBag(path, storage, compress=compress)
    for t, ty in TOPICS.items():
        bag.add_topic(t, ty)
    cls = store.types["std_msgs/msg/String"]
    for k in range(n):
        topic = rng.choice(list(TOPICS))
        ts = (1_000_000 + 1000 * (k // 3) - (50_000 if k % 97 == 0 else 0)) if back \
            else 1_000_000 + 1000 * k
        data = f"{k}:" + "x" * rng.randint(0, 300)
        bag.write(topic, ts, bytes(store.serialize_cdr(cls(data=data), TOPICS[topic])))
    return bag.close()


@pytest.mark.skipif(not SAMPLE.is_dir(), reason="no sample bag")
@pytest.mark.parametrize("topics", [None, list(INPUT_TOPICS), ["/flexobs/state"]])
def test_sample_bag_same_messages(topics):
    used, fast = read(SAMPLE, topics, True)
    assert used
    assert fast == read(SAMPLE, topics, False)[1]
    assert len(fast) > 1000


@pytest.mark.parametrize("back", [True, False])
@pytest.mark.parametrize("compress", [False, True])
def test_written_bags_same_messages(tmp_path, compress, back):
    bag = make(tmp_path / "b", compress=compress, back=back)
    with bc.BagReader(bag) as reader:
        chunks = sorted(reader.reader.storage.storages[0].chunks, key=lambda c: c.message_start_time)
    assert len(chunks) >= 2
    overlap = any(a.message_end_time >= b.message_start_time for a, b in zip(chunks, chunks[1:], strict=False))
    assert overlap == back      # both paths of the reader: merge of overlapping chunks, or not
    for topics in (None, ["/b"], ["/a", "/c"]):
        used, fast = read(bag, topics, True)
        assert used and fast == read(bag, topics, False)[1]
    times = [m[3] for m in fast]
    assert times == sorted(times)


def test_sqlite_keeps_rosbags_path(tmp_path):
    bag = make(tmp_path / "s", storage="sqlite3", n=300)
    used, msgs = read(bag, None, True)
    assert not used and msgs == read(bag, None, False)[1] and len(msgs) == 300
