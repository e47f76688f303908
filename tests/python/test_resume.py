"""Files appear only when complete; re-runs skip them and redo the rest.

- a re-run leaves complete episodes untouched and deletes stale `.partial` files;
- a recorder killed outright (SIGKILL) leaves only complete `.mcap` files, plus
  partials that the next run deletes and records again;
- Ctrl-C stops the recorder with exit code 130 and no partial file.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from conftest import TASK, collect, record, record_args, recorder_env
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

# Test episodes are always kept, and 30 steps are enough here.
SHORT = dict(train_episodes=0, max_steps=30)
#: Episodes of a recording that is interrupted: enough that it is still running
#: seconds after its first file appears, however busy the machine is.
INTERRUPTED = 12


def complete_files(archive):
    return sorted(archive.glob("*/*/*.mcap"))


def assert_complete(path):
    """A complete episode file, with a real picture in it (several episodes ran
    in each worker here: GL state must not leak from one to the next)."""
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None, path
        names = [record.name for record in reader.iter_metadata()]
        *_, (_, _, _, last) = reader.iter_decoded_messages(topics=["/camera/corner/image"])
    assert names == ["pvrkit.episode", "pvrkit.outcome"], path
    assert len(set(last.data)) > 10, f"{path}: blank last frame"


def test_rerun_skips_complete_and_redoes_partial(tmp_path, descriptor_set):
    record(tmp_path, descriptor_set, test_episodes=1, **SHORT)
    done = tmp_path / TASK / "test" / "1000000.mcap"
    before = done.stat()
    stale = tmp_path / TASK / "test" / "1000001.mcap.partial"
    stale.write_bytes(b"half an episode")

    result = record(tmp_path, descriptor_set, test_episodes=2, **SHORT)
    assert "recorded 1 episodes (1 already complete, skipped)" in result.stderr
    assert not stale.exists()
    assert done.stat().st_mtime_ns == before.st_mtime_ns and done.stat().st_ino == before.st_ino
    for path in complete_files(tmp_path):
        assert_complete(path)
    assert [p.name for p in complete_files(tmp_path)] == ["1000000.mcap", "1000001.mcap"]


def _interruptible():
    """Ctrl-C's default action in the recorder, as in a terminal: a test run
    started as a background job of a script inherits SIGINT ignored, and
    Python then installs no KeyboardInterrupt handler."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start(out, descriptor_set, **options):
    return subprocess.Popen(
        [sys.executable, "-m", "pvrkit_collect", *record_args(out, descriptor_set, **options)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=recorder_env(),
        start_new_session=True,  # its own process group, like a shell job
        preexec_fn=_interruptible,
    )


def wait_for_first_file(out, process, timeout=60.0):
    deadline = time.monotonic() + timeout
    while not complete_files(out):
        assert process.poll() is None, process.communicate()[1]
        assert time.monotonic() < deadline, "no episode completed in time"
        time.sleep(0.05)


def test_killed_recorder_leaves_complete_files(tmp_path, descriptor_set):
    options = dict(test_episodes=INTERRUPTED, **SHORT)
    process = start(tmp_path, descriptor_set, **options)
    wait_for_first_file(tmp_path, process)
    os.killpg(process.pid, signal.SIGKILL)
    process.communicate()
    survivors = complete_files(tmp_path)
    assert 1 <= len(survivors) < INTERRUPTED
    for path in survivors:
        assert_complete(path)

    result = record(tmp_path, descriptor_set, **options)
    assert f"({len(survivors)} already complete, skipped)" in result.stderr
    assert len(complete_files(tmp_path)) == INTERRUPTED
    assert not list(tmp_path.rglob("*.partial"))


def test_ctrl_c_exits_cleanly(tmp_path, descriptor_set):
    process = start(tmp_path, descriptor_set, test_episodes=INTERRUPTED, **SHORT)
    wait_for_first_file(tmp_path, process)
    os.killpg(process.pid, signal.SIGINT)  # what a terminal sends the whole job
    _, stderr = process.communicate(timeout=30)
    assert process.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr, stderr
    assert not list(tmp_path.rglob("*.partial"))
    for path in complete_files(tmp_path):
        assert_complete(path)


def test_failed_train_seeds_go_to_failed_until_the_cap(tmp_path, descriptor_set):
    # Two steps are too few for any expert: every train seed fails.
    result = collect(*record_args(tmp_path, descriptor_set, train_episodes=2, max_steps=2))
    assert result.returncode == 0, result.stderr
    assert "warning: drawer-open: only 0 of 2 train episodes succeeded after trying 18 seeds" in result.stderr
    assert not (tmp_path / TASK / "train").exists()
    failed = sorted(int(p.stem) for p in (tmp_path / TASK / "failed").glob("*.mcap"))
    assert failed == list(range(18))  # 4N + 10 tries
