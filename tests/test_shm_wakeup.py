"""The shm link's wake-up cannot be lost (rtloop/wire/shm.py): the reader reads the doorbell,
looks for a message, and only then sleeps in FUTEX_WAIT on the doorbell value it read, so a
message posted in between (the race of a lost wake-up) makes the kernel refuse the sleep at
once (EAGAIN). Reproduced with an injected schedule: the writer posts exactly there, in the
same thread, and the real futex calls are recorded; no timing is asserted."""

from __future__ import annotations

import ctypes
import errno

import pytest

from rtloop.wire import shm

pytestmark = pytest.mark.skipif(shm._SYSCALL is None, reason="needs the Linux futex")


def record_futex(monkeypatch, op: int) -> list[tuple[int, int]]:
    """The real futex calls of kind ``op`` (FUTEX_WAIT, FUTEX_WAKE) made from now on, each as
    (result, errno), in a list that fills as they happen."""
    real_syscall, calls = shm._SYSCALL, []

    def recording_syscall(number, address, kind, *rest):
        result = real_syscall(number, address, kind, *rest)
        if kind == op:
            calls.append((result, ctypes.get_errno()))
        return result

    monkeypatch.setattr(shm, "_SYSCALL", recording_syscall)
    return calls


def test_a_message_posted_between_the_look_and_the_sleep_is_not_slept_through(monkeypatch,
                                                                              shm_name):
    server = shm.ShmServer(f"shm://{shm_name}")
    client = shm.ShmClient(f"shm://{shm_name}")
    try:
        assert client.post(b"first")
        assert server.receive(1.0) == b"first"
        boxes = client._boxes
        looks, real_take = [], boxes.take

        def take_then_reply():  # the schedule: the reply lands just after the first look
            got = real_take()
            looks.append(got)
            if len(looks) == 1:
                assert got is None
                server.send(b"reply")
            return got

        monkeypatch.setattr(boxes, "take", take_then_reply)
        waits = record_futex(monkeypatch, shm._FUTEX_WAIT)
        reply = client.collect(timeout=30.0)
        assert reply == b"reply"
        assert waits == [(-1, errno.EAGAIN)]  # the sleep was refused at once, not timed out
        assert len(looks) == 2
    finally:
        client.close()
        server.close()


def test_without_a_message_the_sleep_is_a_real_futex_wait_that_times_out(monkeypatch, shm_name):
    """The same recording when nothing comes: the reader does sleep (ETIMEDOUT), so the test
    above tells the refused sleep from one that never happened."""
    server = shm.ShmServer(f"shm://{shm_name}")
    client = shm.ShmClient(f"shm://{shm_name}")
    try:
        waits = record_futex(monkeypatch, shm._FUTEX_WAIT)
        assert client.post(b"unanswered")
        assert client.collect(timeout=0.01) is None
        assert waits and all(w == (-1, errno.ETIMEDOUT) for w in waits)
    finally:
        client.close()
        server.close()
