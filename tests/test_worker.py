"""fleet.worker: a child process fed through a pipe."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from fleet.worker import Worker

BIG = 8 << 20  # far larger than a pipe's buffer: written in pieces while the child reads


@pytest.fixture(autouse=True)
def ctrl_c_raises():
    """Ctrl-C as an interactive Python has it (a suite started in the background by a
    non-interactive shell inherits SIGINT ignored)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def _record_sizes(messages, path: str) -> None:
    time.sleep(0.5)  # the parent's big message fills the pipe and waits meanwhile
    Path(path).write_text(json.dumps([len(m) for m in messages]))


@pytest.mark.process
def test_ctrl_c_during_a_send_comes_after_the_whole_message(tmp_path):
    """Ctrl-C while a message is half written: the interrupt comes out of send once the message
    is in the pipe whole, so the child reads it and the end marker, and close returns."""
    out = tmp_path / "sizes.json"
    worker = Worker(_record_sizes, (str(out),), "test-worker")
    timer = threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT))  # while send waits for the child
    timer.start()
    started = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        worker.send(b"x" * BIG)
    assert time.monotonic() - started > 0.4  # it was raised after the child began reading
    closing = threading.Thread(target=lambda: setattr(closing, "failure", worker.close()), daemon=True)
    closing.start()
    closing.join(20)
    if closing.is_alive():  # the old failure: both sides waiting for each other
        worker._proc.kill()
        pytest.fail("close() did not return: the child waits for the rest of a message")
    assert closing.failure is None
    assert json.loads(out.read_text()) == [BIG]


@pytest.mark.process
def test_a_send_without_ctrl_c_and_the_default_handler_after_it(tmp_path):
    out = tmp_path / "sizes.json"
    worker = Worker(_record_sizes, (str(out),), "test-worker")
    worker.send(b"a" * 10)
    worker.send(b"b" * BIG)
    assert worker.close() is None
    assert json.loads(out.read_text()) == [10, BIG]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back as it was
