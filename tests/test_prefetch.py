"""Reading ahead in a background thread: the same records in the same order, the stream's error
where it was raised, and no reader left behind when the consumer stops early."""

import threading
import time

import pytest

from slam_app.pipelines.prefetch import read_ahead


def test_the_records_come_in_order_and_the_reader_runs_ahead():
    read = []

    def stream():
        for index in range(50):
            read.append(index)
            yield index

    records = read_ahead(stream(), depth=2)
    assert next(records) == 0
    deadline = time.monotonic() + 5.0
    while len(read) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(read) >= 3  # read on while the first record was being used
    assert list(records) == list(range(1, 50))


def test_the_streams_error_comes_out_where_it_was_raised():
    def stream():
        yield 1
        yield 2
        raise ValueError("timestamps go backwards at scan 2")

    records = read_ahead(stream())
    assert next(records) == 1 and next(records) == 2
    with pytest.raises(ValueError, match="backwards"):
        next(records)


def test_stopping_early_stops_the_reader():
    def endless():
        index = 0
        while True:
            yield index
            index += 1

    def readers() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if t.name == "slam-app-read-ahead"]

    records = read_ahead(endless())
    assert [next(records) for _ in range(5)] == [0, 1, 2, 3, 4]
    assert len(readers()) == 1
    records.close()
    assert readers() == []
