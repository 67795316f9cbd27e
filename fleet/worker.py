"""A child process fed through a pipe: how a shell puts a sink's work on the machine's other core
(``fleet-sim``'s view file and figures).

:class:`Worker` starts ``target(messages, *args)`` in a child, where ``messages`` yields the byte
strings the parent sends until it closes the worker (or is gone). The child leaves Ctrl-C to the
parent (which then ends its work and closes the worker) and reports one line back: None when
``target`` returned, else why it failed. The pipe holds the parent back when the child falls
behind; a child that failed stops reading, so the parent's next send fails at once
(:meth:`Worker.send` raises OSError) and :meth:`Worker.failure` says why.
"""

from __future__ import annotations

import multiprocessing
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["Worker", "ENDED"]

#: The failure of a child that ended without saying why.
ENDED = "the process ended early"
_END = b""  # what close sends: every message the parent sends is non-empty


class Worker:
    """``target(messages, *args)`` in a child process (``method``: a multiprocessing start method;
    fork shares the parent's memory, nothing to import or pickle again)."""

    def __init__(self, target: Callable[..., None], args: tuple, name: str, method: str = "fork") -> None:
        ctx = multiprocessing.get_context(method)
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, target, args), name=name, daemon=True)
        self._proc.start()
        child.close()

    def send(self, data: bytes) -> None:
        """One message (non-empty). Raises OSError once the child is gone."""
        _send_whole(self._conn, data)

    def failure(self, wait_s: float = 5.0) -> str:
        """Why the child stopped (after a failed :meth:`send`)."""
        try:
            if self._conn.poll(wait_s):
                return self._conn.recv() or ENDED
        except (OSError, EOFError):
            pass
        return ENDED

    def close(self) -> str | None:
        """Tell the child the messages are over and wait for it: None when its target returned,
        else why it did not."""
        try:
            _send_whole(self._conn, _END)
            failure = self._conn.recv()
        except (OSError, EOFError):
            failure = self.failure()
        finally:
            self._conn.close()
            self._proc.join()
        return failure


def _send_whole(conn, data: bytes) -> None:
    """``conn.send_bytes(data)`` with Ctrl-C held back until the message is written whole.

    A message larger than the pipe is written in pieces while the child reads; a KeyboardInterrupt
    between two pieces left half a message in the pipe, and the child, waiting for its rest, read
    the parent's last batch and end marker as part of it: both processes then waited for each
    other (``fleet-sim`` interrupted, about one time in seven). While the message is written, a
    Ctrl-C is only noted; it is raised again, to whatever handler was there, once it is written."""
    if threading.current_thread() is not threading.main_thread():  # signals go to the main thread only
        conn.send_bytes(data)
        return
    noted: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: noted.append(signum))
    try:
        conn.send_bytes(data)
    finally:
        signal.signal(signal.SIGINT, previous)
        if noted:
            signal.raise_signal(signal.SIGINT)


def _messages(conn) -> Iterator[bytes]:
    while True:
        try:
            data = conn.recv_bytes()
        except EOFError:  # the parent is gone: end with what came
            return
        if data == _END:
            return
        yield data


def _serve(conn, target: Callable[..., None], args: tuple[Any, ...]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it ends its work, then this
    failure = None
    try:
        target(_messages(conn), *args)
    except OSError as exc:
        failure = exc.strerror or str(exc)
    except Exception as exc:  # reported to the parent, which raises it
        failure = f"{type(exc).__name__}: {exc}"
    try:
        conn.send(failure)
    except OSError:
        pass
    conn.close()
