"""Read ahead: a data set's stream iterated in a background thread, a few records ahead of the
consumer, so that reading and decompressing the next scan (laspy / lazrs, numpy parsing: both
release the GIL) overlaps the registration of this one.

The records come out in the stream's order, and an exception the stream raises comes out at the
place it was raised; closing the generator (the consumer stops early, an error, Ctrl-C) stops the
reader thread.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Generator, Iterable, Iterator
from typing import TypeVar

Item = TypeVar("Item")

_END = object()


def read_ahead(stream: Iterable[Item], depth: int = 2) -> Iterator[Item]:
    """The items of ``stream``, read up to ``depth`` ahead in one background thread."""
    records: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(entry: tuple[object, BaseException | None]) -> bool:
        while not stop.is_set():
            try:
                records.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def reader() -> None:
        try:
            for item in stream:
                if not put((item, None)):
                    return
        except BaseException as error:  # handed to the consumer, raised there
            put((_END, error))
            return
        finally:
            if isinstance(stream, Generator):  # its files (a bag reader's) close now, not at collection
                stream.close()
        put((_END, None))

    thread = threading.Thread(target=reader, name="slam-app-read-ahead", daemon=True)
    thread.start()
    try:
        while True:
            item, error = records.get()
            if error is not None:
                raise error
            if item is _END:
                return
            yield item
    finally:
        stop.set()
        thread.join()
