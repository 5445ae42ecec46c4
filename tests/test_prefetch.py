"""Reading ahead, in a forked process (the default on Linux) or a thread: the same records in the
same order, the stream's error where it was raised, and no reader left behind when the consumer
stops early."""

import multiprocessing
import os
import threading
import time

import numpy as np
import pytest

from slam_app.errors import ScanError
from slam_app.pipelines.prefetch import READER_NAME, read_ahead, read_ahead_in_process, read_ahead_in_thread

READERS = [read_ahead_in_process, read_ahead_in_thread]


def readers_running() -> int:
    threads = [t for t in threading.enumerate() if t.name == READER_NAME]
    processes = [p for p in multiprocessing.active_children() if p.name == READER_NAME]
    return len(threads) + len(processes)


def test_linux_reads_ahead_in_a_process():
    """lazrs decodes LAZ holding the GIL: a reader thread would stop the registration."""
    records = read_ahead(iter(range(3)))
    assert next(records) == 0
    assert [p.name for p in multiprocessing.active_children()].count(READER_NAME) == 1
    assert list(records) == [1, 2]


@pytest.mark.parametrize("reader", READERS, ids=["process", "thread"])
def test_the_records_come_in_order_and_the_reader_runs_ahead(reader, tmp_path):
    log = tmp_path / "read.txt"  # written by the reader, wherever it runs

    def stream():
        for index in range(50):
            with log.open("a") as out:
                out.write(f"{index}\n")
            yield np.full(1000, index)  # arrays come through as they are

    records = reader(stream(), depth=2)
    assert next(records)[0] == 0
    deadline = time.monotonic() + 5.0
    while (not log.exists() or len(log.read_text().split()) < 3) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(log.read_text().split()) >= 3  # read on while the first record was being used
    assert [int(record[0]) for record in records] == list(range(1, 50))


@pytest.mark.parametrize("reader", READERS, ids=["process", "thread"])
def test_the_streams_error_comes_out_where_it_was_raised(reader):
    def stream():
        yield 1
        yield 2
        raise ScanError("scans/000002.laz", "timestamps go backwards")

    records = reader(stream())
    assert next(records) == 1 and next(records) == 2
    with pytest.raises(ScanError, match="000002.laz: timestamps go backwards"):
        next(records)


def test_an_error_that_cannot_be_pickled_still_comes_out():
    class Unpicklable(Exception):
        def __init__(self, message, handle):
            super().__init__(message)
            self.handle = handle

        def __reduce__(self):
            raise TypeError("no")

    def stream():
        yield 1
        raise Unpicklable("the bag index is broken", lambda: None)

    records = read_ahead_in_process(stream())
    assert next(records) == 1
    with pytest.raises(RuntimeError, match="Unpicklable: the bag index is broken"):
        next(records)


@pytest.mark.parametrize("reader", READERS, ids=["process", "thread"])
def test_stopping_early_stops_the_reader(reader):
    def endless():
        index = 0
        while True:
            yield index
            index += 1

    records = reader(endless())
    assert [next(records) for _ in range(5)] == [0, 1, 2, 3, 4]
    assert readers_running() == 1
    records.close()
    assert readers_running() == 0


def test_a_reader_process_that_dies_is_an_error_not_a_hang():
    def stream():
        yield 1
        os._exit(3)  # as if killed

    with pytest.raises(RuntimeError, match="exit code 3"):  # the record it had not yet sent is lost with it
        list(read_ahead_in_process(stream()))


def test_a_killed_consumer_leaves_no_reader_behind(tmp_path):
    """The consumer (here a child of the test) dies with SIGKILL while its reader blocks on a
    full queue: the reader ends too, instead of keeping the consumer's files (a run's LOCK)."""
    import pathlib
    import signal
    import subprocess
    import sys

    pid_file = tmp_path / "reader.pid"
    code = f"""
import os, pathlib, time
from slam_app.pipelines.prefetch import read_ahead_in_process
def endless():
    pathlib.Path({str(pid_file)!r}).write_text(str(os.getpid()))
    while True:
        yield 0
records = read_ahead_in_process(endless())
next(records)
time.sleep(60)
"""
    consumer = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.monotonic() + 30.0
    while not pid_file.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    reader = int(pid_file.read_text())
    consumer.send_signal(signal.SIGKILL)
    consumer.wait()
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:
            state = (pathlib.Path("/proc") / str(reader) / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            break
        if state == "Z":  # ended, not yet reaped by whoever adopted it
            break
        time.sleep(0.05)
    else:
        os.kill(reader, signal.SIGKILL)
        pytest.fail("the reader outlived its killed consumer")


def test_stopping_early_under_the_clis_sigterm_handler_does_not_hang():
    """The CLI takes SIGTERM like Ctrl-C (a Python handler); a forked reader blocked on a full
    queue inherits it, so stopping it must not rely on SIGTERM."""
    import signal

    def endless():
        while True:
            yield np.zeros(100_000)  # fills the pipe: the reader blocks in put

    def _terminate(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        records = read_ahead_in_process(endless())
        next(records)
        time.sleep(0.5)
        started = time.monotonic()
        records.close()
        assert time.monotonic() - started < 5.0 and readers_running() == 0
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_a_record_that_cannot_be_sent_is_an_error_not_a_silent_loss():
    def stream():
        yield 1
        yield lambda: None  # as a loader's camera frame once was

    records = read_ahead_in_process(stream())
    assert next(records) == 1
    with pytest.raises(RuntimeError, match="a function record cannot be sent from the reader process"):
        next(records)


def test_camera_frames_cross_to_the_consumer_and_load_there(shared_data):
    """EuRoC's frames load their images lazily: the loader must survive pickling."""
    from slam_app.datasets import open_dataset
    from slam_app.types import CameraFrame

    dataset = open_dataset(shared_data / "euroc_v101_micro")
    frames = [item for item in read_ahead_in_process(dataset.stream(max_frames=2)) if isinstance(item, CameraFrame)]
    assert len(frames) >= 2 and frames[0].load().shape == (480, 752)
