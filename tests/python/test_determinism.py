"""The same seed gives the same episode: actions, states and frames.

The seed is recorded a second time in a fresh process with one worker (the
first recording ran two workers alongside another episode), and every
message must come out byte for byte the same.
"""

from __future__ import annotations

from conftest import TASK, record
from mcap.reader import make_reader


def raw_messages(path):
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        return [(channel.topic, message.log_time, message.sequence, message.data) for _, channel, message in reader.iter_messages()]


def test_same_seed_same_episode(small_archive, descriptor_set, tmp_path):
    record(
        tmp_path, descriptor_set, train_episodes=1, test_episodes=0,
        cameras="corner,behindGripper", post_success_steps=2, workers=1,
    )  # fmt: skip
    first = raw_messages(small_archive / TASK / "train" / "0.mcap")
    second = raw_messages(tmp_path / TASK / "train" / "0.mcap")
    assert len(first) == len(second) and len(first) > 0
    for a, b in zip(first, second):
        assert a == b, f"{a[0]} step {a[2]} differs"
