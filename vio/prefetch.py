"""Decode ahead: run an iterator in a worker thread, handing its items over through a bounded queue.

Frame decoding (PNG reading, ROS message unpacking) releases the GIL inside OpenCV
and numpy, so a second core decodes frame k+1 while the first tracks frame k. The
queue holds at most ``depth`` items, so memory stays flat whatever the sequence
length; items come out in the order the iterator made them, so a run gives the same
result with or without the worker.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
from typing import TypeVar

T = TypeVar("T")

_DONE = object()


class _Failure:
    def __init__(self, err: BaseException) -> None:
        self.err = err


def prefetch(items: Iterator[T], depth: int = 4, prepare: Callable[[T], None] | None = None) -> Iterator[T]:
    """Yield the items of ``items`` produced by a daemon thread, at most ``depth`` ahead.

    ``prepare(item)`` runs in the worker on each item before it is handed over (e.g.
    :meth:`vio.types.StereoFrame.decode_right`, which keeps a decoding error for the
    consumer's first read, so a run fails where it would without the worker).
    An exception raised by the iterator is re-raised here, at the item where it happened.
    Closing the generator early (``break``, an error downstream) stops the worker.
    """
    q: queue.Queue = queue.Queue(maxsize=max(int(depth), 1))
    stop = threading.Event()

    def work() -> None:
        try:
            for item in items:
                if prepare is not None:
                    prepare(item)
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(_DONE)
        except BaseException as err:  # handed to the consumer, which raises it
            q.put(_Failure(err))

    worker = threading.Thread(target=work, name="vio-decode", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is _DONE:
                return
            if isinstance(item, _Failure):
                raise item.err
            yield item
    finally:
        stop.set()
        while worker.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                worker.join(timeout=0.05)
