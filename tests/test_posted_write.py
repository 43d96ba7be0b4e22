"""A realtime write through the daq driver goes out at once, as a card's D/A register write
does, and the next exchange takes its reply first, with the same checks: over shm and ipc,
with an emulator that is not being served while the driver writes (so a write that waited
for its reply could only fail), the write returns, runs once when serving resumes, and the
next read or safe stop takes its reply; a write nobody answers ends the run at the next read,
naming the write. Over shm the read is the card's newest scan (no request): it counts none, and
it is one acquired after the write took effect."""

from __future__ import annotations

import threading

import pytest
from test_emulator_link import STEP, ServerThread

from drivers import make_driver
from rtloop.config.schema import load_config
from rtloop.errors import DriverError
from rtloop.wire import shm
from runs import OFFLINE

# realtime cards served in a thread, on the wall clock
pytestmark = pytest.mark.realtime


class PausableServer(ServerThread):
    """A realtime DaqServer whose serving thread can stop and start again."""

    def pause(self) -> None:
        self._stop = True
        self.thread.join()

    def resume(self) -> None:
        self._stop = False
        self.thread = threading.Thread(target=self.server.serve, args=(lambda: self._stop,))
        self.thread.start()

    def close(self) -> None:
        """Stop serving (if it still does) and close the server."""
        if self._stop:
            self.server.close()
        else:
            super().close()

    def config(self, *overrides: str):
        """A realtime run's config whose daq driver talks to this server."""
        return load_config(STEP, [
            *OFFLINE, 'driver.kind="daq"', f'driver.daq.endpoint="{self.server.endpoint}"',
            'run.clock="realtime"', *overrides])

    def open_driver(self, *overrides: str):
        driver = make_driver(self.config(*overrides))
        driver.open()
        return driver


@pytest.fixture(params=["shm", "ipc"])
def served(request, tmp_path, shm_name):
    endpoint = f"shm://{shm_name}" if request.param == "shm" else f"ipc://{tmp_path}/rt.ipc"
    s = PausableServer(endpoint, "realtime")
    yield s
    s.close()


def _driver(served: PausableServer, timeout: float, retries: int):
    driver = served.open_driver(f"driver.daq.timeout={timeout}", f"driver.daq.retries={retries}")
    driver.read()
    return driver


def test_a_realtime_write_returns_at_once_and_the_next_read_takes_its_reply(served):
    driver = _driver(served, timeout=2.0, retries=0)  # a write that waited would fail: 1 attempt
    card, counters = served.card, served.server.counters
    zero = card.ao_codes[0]
    served.pause()  # nobody answers from here
    before = counters["requests"]
    driver.write([12.0])  # returns without a reply
    assert card.ao_codes == [zero] and counters["requests"] == before  # not taken yet
    served.resume()
    read_requests = 0 if served.server.endpoint.startswith(shm.SCHEME) else 1  # shm: a scan
    sample = driver.read()  # first the write's reply, then the read's
    assert card.ao_codes == [4095] and card.enabled and card.motor == [12.0]
    assert counters["requests"] == before + 1 + read_requests  # the write ran once
    assert counters["retried"] == 0
    assert sample.raw[-1] == 1  # the ready bit: the sample is one after the enable
    driver.write([0.0])
    driver.safe_stop()  # takes the write's reply, then the stop's: confirmed
    assert card.motor == [0.0] and not card.enabled
    assert counters["requests"] == before + 3 + read_requests
    driver.close()


def test_a_realtime_write_nobody_answers_ends_the_run_at_the_next_read(served):
    # 0.2 s, not less: the open's own exchanges (hello, reset, a read) use it too, and a loaded
    # CI machine once took longer than 50 ms to answer one of them
    driver = _driver(served, timeout=0.2, retries=1)
    served.pause()
    driver.write([1.0])
    with pytest.raises(DriverError, match="did not answer the write request within 2 x 200 ms"):
        driver.read()
    served.resume()
    driver.safe_stop()  # nothing pending any more: the stop itself, confirmed
    assert served.card.motor == [0.0] and not served.card.enabled
    driver.close()
