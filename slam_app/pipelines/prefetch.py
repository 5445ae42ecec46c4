"""Read ahead: a data set's stream iterated a few records ahead of the consumer, so that reading
and decoding the next scan overlaps the registration of this one.

``read_ahead`` reads in a forked child process on Linux, else in a thread (and in a thread
inside a multiprocessing pool's worker, which may not start processes). A thread is not enough
for LAZ: lazrs decodes holding the GIL, and a reader thread then stops the registration while it
decodes (a pure-Python loop ran at 11 % of its speed beside one;
kitti_hdl64_101 takes about 25 ms a scan to decode). The child sends each record pickled (a few
ms for a 120k-point scan).

The records come out in the stream's order, and an exception the stream raises comes out at the
place it was raised; closing the generator (the consumer stops early, an error, Ctrl-C) stops the
reader.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import pickle
import queue
import signal
import sys
import threading
from collections.abc import Generator, Iterable, Iterator
from typing import TypeVar

Item = TypeVar("Item")

_END = object()


READER_NAME = "slam-app-read-ahead"
PR_SET_PDEATHSIG = 1  # prctl(2)


def read_ahead(stream: Iterable[Item], depth: int = 2) -> Iterator[Item]:
    """The items of ``stream`` (picklable), read up to ``depth`` ahead in a forked child process
    on Linux (where this process may start one), else in a thread (fork is unsafe on macOS, and
    a parent's death ends its reader only on Linux)."""
    daemon = multiprocessing.current_process().daemon  # a pool's worker may not start processes
    if sys.platform.startswith("linux") and not daemon:
        return read_ahead_in_process(stream, depth)
    return read_ahead_in_thread(stream, depth)


def read_ahead_in_process(stream: Iterable[Item], depth: int = 2) -> Iterator[Item]:
    """The items of ``stream``, read up to ``depth`` ahead in a forked child process (started
    with the first item asked for)."""
    context = multiprocessing.get_context("fork")
    records = context.Queue(maxsize=depth)

    consumer = os.getpid()

    def reader() -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the consumer's to handle
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the consumer's handler (the run lifecycle's)
        _die_with(consumer)
        _plain_logging()
        try:
            for item in stream:
                records.put((False, _pickled(item)))
        except BaseException as error:  # handed to the consumer, raised there
            records.put((True, _picklable(error)))
            return
        finally:
            if isinstance(stream, Generator):
                stream.close()
        records.put((True, None))  # (ended, the item or the error that ended it)

    process = context.Process(target=reader, name=READER_NAME, daemon=True)
    process.start()
    try:
        while True:
            try:
                ended, item = records.get(timeout=1.0)
            except queue.Empty:
                if process.is_alive():
                    continue
                try:  # it may have sent its last record just before it ended
                    ended, item = records.get(timeout=0.5)
                except queue.Empty:
                    raise RuntimeError(f"the reader process stopped (exit code {process.exitcode}) before "
                                       "the end of the recording") from None
            if ended:
                if item is not None:
                    raise item
                return
            yield pickle.loads(item)
    finally:
        if process.is_alive():
            process.kill()  # it holds nothing to clean up; it may be blocked on a full queue
        process.join()
        records.close()


def _die_with(parent: int) -> None:
    """End this (forked) process when ``parent`` ends, however it ends: a consumer killed with
    SIGKILL leaves no reader behind, holding its inherited files (a run directory's LOCK)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):  # not Linux
        pass
    if os.getppid() != parent:  # it ended before the line above
        os._exit(0)


def _pickled(item: object) -> bytes:
    """``item`` pickled here, in the reader, so that one that cannot be is the stream's error
    (multiprocessing's own pickling would drop it with a traceback and go on)."""
    try:
        return pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception as exc:
        raise RuntimeError(f"a {type(item).__name__} record cannot be sent from the reader process: {exc}") from None


def _picklable(error: BaseException) -> BaseException:
    """``error``, or a RuntimeError with its type and message where it does not come back from
    pickling as it was."""
    try:
        pickle.loads(pickle.dumps(error))
    except Exception:
        return RuntimeError(f"{type(error).__name__}: {error}")
    return error


def _plain_logging() -> None:
    """The reader logs through a plain stderr handler: the consumer's handlers (rich's console)
    may have held their locks in another thread at the fork, and would wait on them forever."""
    root = logging.getLogger()
    level = root.level
    for handler in list(root.handlers):
        root.removeHandler(handler)
    root.addHandler(logging.StreamHandler(sys.stderr))
    root.setLevel(level)


def read_ahead_in_thread(stream: Iterable[Item], depth: int = 2) -> Iterator[Item]:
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

    thread = threading.Thread(target=reader, name=READER_NAME, daemon=True)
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
