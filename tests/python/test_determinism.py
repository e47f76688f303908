"""The same seed gives the same episode: actions, states and frames.

The small archive was recorded by two workers, one episode each. Here the
same two episodes are recorded again by a single worker, one after the other
in one process, and every message must come out byte for byte the same: the
outcome depends on the seed alone, not on the process or what ran before.
"""

from __future__ import annotations

import pytest
from conftest import TASK, record
from mcap.reader import make_reader


def raw_messages(path):
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        return [(channel.topic, message.log_time, message.sequence, message.data) for _, channel, message in reader.iter_messages()]


@pytest.fixture(scope="module")
def again(small_archive, descriptor_set, tmp_path_factory):
    out = tmp_path_factory.mktemp("again")
    record(
        out, descriptor_set, train_episodes=1, test_episodes=1,
        cameras="corner,behindGripper", post_success_steps=2, workers=1,
    )  # fmt: skip
    return out


@pytest.mark.parametrize("episode", ["train/0.mcap", "test/1000000.mcap"])
def test_same_seed_same_episode(small_archive, again, episode):
    first = raw_messages(small_archive / TASK / episode)
    second = raw_messages(again / TASK / episode)
    assert len(first) == len(second) and len(first) > 0
    for a, b in zip(first, second):
        assert a == b, f"{a[0]} step {a[2]} differs"
