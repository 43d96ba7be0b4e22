"""The real-time process holds the tick and the driver, nothing else.

Each test runs a real ``rtloop run`` (in a subprocess, observed from inside the loop's process
by tests/probe_run.py where the property is about that process) and would fail if the loop's
process again served telemetry, the run log, the control channel or ZAP itself.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from rtloop.core import ring
from rtloop.errors import ExitCode
from rtloop.runner.runlog import read_log
from runs import OFFLINE_ARGS

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
PROBE = ROOT / "tests" / "probe_run.py"
PYTHON = sys.executable
MEMORY_SYSCALLS = {"mmap", "munmap", "brk", "madvise", "mremap", "mprotect"}


def probe(tmp_path: Path, *args: str, sample: str = "", mark: str = "", ticks_fd=None,
          wrap: list[str] | None = None, **popen) -> subprocess.Popen:
    """``rtloop ARGS`` under tests/probe_run.py (PROBE.json in tmp_path)."""
    argv = [PYTHON, str(PROBE), str(tmp_path / "probe.json")]
    if sample:
        argv += ["--sample", sample]
    if mark:
        argv += ["--mark", mark]
    if ticks_fd is not None:
        argv += ["--ticks-fd", str(ticks_fd)]
        popen["pass_fds"] = (ticks_fd,)
    argv += ["--", *map(str, args)]
    return subprocess.Popen((wrap or []) + argv, cwd=ROOT, **popen)


def probed(tmp_path: Path) -> dict:
    """What the probe of :func:`probe` wrote: the run's pid, its samples, ..."""
    return json.loads((tmp_path / "probe.json").read_text())


def companions_of(marker: str) -> list[int]:
    """Pids of companion processes whose command line holds ``marker`` (a path of the test)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"rtloop.runner.companion" in cmdline and any(marker.encode() in a for a in cmdline):
            pids.append(int(entry.name))
    return pids


def kill_companions(marker: str) -> None:
    for pid in companions_of(marker):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def consecutive_ticks(log) -> int:
    t = log.column("t")
    np.testing.assert_array_equal(np.round(t / 0.005), np.arange(len(t)))
    return len(t)


# ------------------------------------------------------------------------- the ring itself

def test_a_full_ring_refuses_and_never_overwrites(tmp_path):
    path = tmp_path / "r"
    ring.create(path, 8, 16)
    writer, reader = ring.RingWriter(path), ring.RingReader(path)
    record = struct.Struct("<2d")
    assert all(writer.try_put(ring.ROW, record, k, -k) for k in range(8))
    assert not writer.try_put(ring.ROW, record, 99, 99) and writer.full == 1
    assert [record.unpack(reader.get()[1]) for _ in range(3)] == [(0, 0), (1, -1), (2, -2)]
    assert all(writer.try_put(ring.ROW, record, k, -k) for k in range(8, 11))  # room again
    assert not writer.try_put(ring.ROW, record, 99, 99)
    got = [record.unpack(r[1])[0] for r in iter(reader.get, None)]
    assert got == list(range(3, 11)) and reader.get() is None
    assert writer.put_message(ring.EVENT, b"e" * 40)  # three slots of 16 bytes
    assert reader.get_message() == (ring.EVENT, b"e" * 40)
    writer.close()
    reader.close()


def test_a_reader_after_the_writer_was_killed_drains_every_committed_record(tmp_path):
    """The writer is a process SIGKILLed at a random point of a stream of records; a reader
    that attaches afterwards gets exactly 0..n-1, no more, nothing torn."""
    path = tmp_path / "r"
    ring.create(path, 1 << 16, 64)
    script = (f"import struct, sys\nsys.path.insert(0, {str(ROOT)!r})\n"
              "from rtloop.core import ring\n"
              f"w = ring.RingWriter({str(path)!r}); s = struct.Struct('<8d'); k = 0\n"
              "print('go', flush=True)\n"
              "while w.try_put(ring.ROW, s, k, *[k * 0.5] * 7): k += 1\n"
              "import time; time.sleep(60)\n")
    proc = subprocess.Popen([PYTHON, "-c", script], stdout=subprocess.PIPE)
    assert proc.stdout.readline() == b"go\n"
    time.sleep(0.05)
    proc.kill()
    proc.wait()
    reader = ring.RingReader(path)
    values = [struct.unpack("<8d", r[1]) for r in iter(reader.get, None)]
    assert values and [v[0] for v in values] == list(range(len(values)))
    assert all(v[1:] == (v[0] * 0.5,) * 7 for v in values)
    reader.close()
    # A record whose seq is there but whose payload is not (a weakly ordered CPU, or a writer
    # killed mid-record) is not read: its CRC does not match.
    ring.create(tmp_path / "t", 4, 16)
    writer = ring.RingWriter(tmp_path / "t")
    writer.try_put(ring.ROW, struct.Struct("<2d"), 1.0, 2.0)
    writer.try_put(ring.ROW, struct.Struct("<2d"), 3.0, 4.0)
    slot = ring.SLOTS_OFFSET + writer.slot_size + ring.SLOT_HEADER
    writer._mm[slot:slot + 8] = struct.pack("<d", 5.0)
    reader = ring.RingReader(tmp_path / "t")
    assert reader.get() is not None and reader.get() is None
    writer.close()
    reader.close()
    assert zlib.crc32(b"") == 0


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to give a file to another user")
def test_a_ring_or_its_folder_that_is_not_private_is_refused(tmp_path):
    """A ring another user owns, or one group or others may write (or whose folder they may
    write, without the sticky bit), is refused at open naming owner and mode: it would be the
    loop's log, or its source of stops and changes. The companion says so and exits 3."""
    folder = tmp_path / "run"
    folder.mkdir(mode=0o700)
    path = folder / "out.ring"
    ring.create(path, 8, 16)
    for side in (ring.RingReader, ring.RingWriter):
        side(path).close()  # private: opened
    os.chown(path, 65534, -1)
    for side in (ring.RingReader, ring.RingWriter):
        with pytest.raises(ring.RingError, match=r"owned by nobody \(uid 65534\) with mode "
                                                 "0600; shared memory is trusted only"):
            side(path)
    os.chown(path, 0, -1)
    os.chmod(path, 0o606)
    with pytest.raises(ring.RingError, match="owned by root \\(uid 0\\) with mode 0606"):
        ring.RingReader(path)
    os.chmod(path, 0o600)
    folder.chmod(0o777)
    with pytest.raises(ring.RingError, match=f"{folder}: owned by root \\(uid 0\\) with mode 0777"):
        ring.RingReader(path)
    folder.chmod(0o1777)  # sticky, as /dev/shm: no one can replace our file there
    ring.RingReader(path).close()
    folder.chmod(0o700)
    os.symlink(path, folder / "link.ring")  # no symlink followed
    with pytest.raises(ring.RingError):
        ring.RingReader(folder / "link.ring")
    ring.create(folder / "in.ring", 8, 16)
    (folder / "header.msgpack").write_bytes(msgpack.packb({"columns": ["t"], "period": 0.005}))
    os.chown(folder / "in.ring", 65534, -1)
    done = subprocess.run([PYTHON, "-m", "rtloop.runner.companion", "--dir", str(folder),
                           "--loop-pid", str(os.getpid()), "--config", str(CONFIGS / "step.toml")],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    ready = json.loads(done.stdout)
    assert done.returncode == 3 and ready["exit"] == 3 and not ready["ready"], done
    assert "in.ring: owned by nobody (uid 65534) with mode 0600" in ready["error"]


# ------------------------------------------------------------------------- the loop's process

def test_the_loop_process_has_no_threads_but_its_own(tmp_path):
    """With the run log, telemetry and the control channel on, the loop's process has one
    Python thread, one OS task and no socket; the companion serves all three."""
    proc = probe(tmp_path, "run", CONFIGS / "step.toml", *OFFLINE_ARGS, "--clock", "lockstep",
                 "--log", tmp_path / "a.rtlog", "--telemetry", f"ipc://{tmp_path}/tl",
                 "--control", f"ipc://{tmp_path}/ctl", sample="10,2000,3990",
                 stdout=subprocess.DEVNULL)
    assert proc.wait(timeout=120) == 0
    result = probed(tmp_path)
    assert len(result["samples"]) == 3
    for s in result["samples"]:
        assert s["threads"] == ["MainThread"], s
        assert len(s["tasks"]) == 1, s  # no OpenBLAS, ZMQ or ZAP thread either
        assert s["sockets"] == [], s
    assert len(read_log(tmp_path / "a.rtlog").data) == 4000


def test_the_identification_experiment_runs_isolated_like_a_run(tmp_path):
    """`rtloop identify` is a run like any other: the log (with its [identify] header) and the
    telemetry in the companion, the loop's process alone with its thread."""
    from rtloop.identify.config import load_identify_config

    config, settings = load_identify_config(CONFIGS / "identify.toml")
    log = tmp_path / "identify.rtlog"
    proc = probe(tmp_path, "identify", CONFIGS / "identify.toml", "--log", log,
                 "--out", tmp_path / "model.toml", "--set", "telemetry.enabled=true",
                 "--set", f'telemetry.endpoint="ipc://{tmp_path}/tl"', sample="10,2000",
                 stdout=subprocess.DEVNULL)
    assert proc.wait(timeout=120) == 0
    result = probed(tmp_path)
    assert len(result["samples"]) == 2
    for s in result["samples"]:
        assert s["threads"] == ["MainThread"] and len(s["tasks"]) == 1, s
        assert s["sockets"] == [], s
    run = read_log(log)
    assert len(run.data) == config.run.ticks and consecutive_ticks(run) == config.run.ticks
    assert run.header["identify"]["dwell"] == settings.dwell
    assert (tmp_path / "model.toml").exists()


@pytest.mark.parametrize("link", ["shm", "ipc"])
def test_with_the_daq_driver_only_the_drivers_socket_and_libzmq_threads(tmp_path, link):
    """Over ipc the daq driver's own ZeroMQ socket brings libzmq's two threads (its I/O thread
    and its reaper, not Python threads, no GIL) and one socket: those, and nothing else. Over
    shm (its child's default link) not even those: one task, no socket."""
    proc = probe(tmp_path, "run", CONFIGS / "step.toml", *OFFLINE_ARGS, "--clock", "lockstep",
                 "--duration", "1", "--log", tmp_path / "a.rtlog",
                 "--telemetry", f"ipc://{tmp_path}/tl", "--set", 'driver.kind="daq"',
                 "--set", f'driver.daq.child_link="{link}"',
                 sample="10,150", stdout=subprocess.DEVNULL)
    assert proc.wait(timeout=120) == 0
    for s in probed(tmp_path)["samples"]:
        assert s["threads"] == ["MainThread"], s
        if link == "ipc":
            assert sorted(s["tasks"][1:]) == ["ZMQbg/IO/0", "ZMQbg/Reaper"], s
            assert len(s["sockets"]) == 1, s
        else:
            assert len(s["tasks"]) == 1 and s["sockets"] == [], s


def test_with_the_can_driver_one_thread_and_the_drivers_socket(tmp_path):
    """The CAN driver (python-can's socketcand client to the spawned drive) needs no thread of
    its own in the loop's process: one task, and its one socket."""
    proc = probe(tmp_path, "run", CONFIGS / "can_step.toml", "--clock", "lockstep",
                 "--duration", "1", "--log", tmp_path / "a.rtlog",
                 "--telemetry", f"ipc://{tmp_path}/tl", sample="10,150",
                 stdout=subprocess.DEVNULL)
    assert proc.wait(timeout=120) == 0
    for s in probed(tmp_path)["samples"]:
        assert s["threads"] == ["MainThread"] and len(s["tasks"]) == 1, s
        assert len(s["sockets"]) == 1, s


@pytest.mark.skipif(shutil.which("strace") is None, reason="strace is not installed")
def test_a_tick_makes_no_system_call_for_telemetry_or_the_log(tmp_path):
    """strace of a run with the log, telemetry (a subscriber connected) and the control
    channel on, in-process driver: between ticks 1000 and 1100 the loop's thread makes no
    system call at all but the probe's markers (and the allocator's memory calls, if any)."""
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(f"ipc://{tmp_path}/tl")
    traces = tmp_path / "trace"
    traces.mkdir()
    try:
        proc = probe(tmp_path, "run", CONFIGS / "step.toml", *OFFLINE_ARGS, "--clock", "lockstep",
                     "--log", tmp_path / "a.rtlog", "--telemetry", f"ipc://{tmp_path}/tl",
                     "--control", f"ipc://{tmp_path}/ctl",
                     "--set", "telemetry.wait_for_subscriber=30", mark="1000:1100",
                     wrap=["strace", "-ff", "-qq", "-o", str(traces / "t")],
                     stdout=subprocess.DEVNULL)
        assert proc.wait(timeout=180) == 0
        assert sub.poll(5000)  # the subscriber got ticks: telemetry was really on
    finally:
        sub.close()
    pid = probed(tmp_path)["pid"]
    lines = (traces / f"t.{pid}").read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if "rtloop-probe-mark/1000" in line)
    last = next(i for i, line in enumerate(lines) if "rtloop-probe-mark/1099" in line)
    calls = [line.split("(", 1)[0] for line in lines[first:last + 1]
             if "rtloop-probe-mark/" not in line]
    assert set(calls) <= MEMORY_SYSCALLS, calls
    assert len(read_log(tmp_path / "a.rtlog").data) == 4000


ATTACKER = """
import os, sys, zmq
sub = zmq.Context().socket(zmq.SUB)
sub.connect(sys.argv[1])
for _ in range(10):
    sub.setsockopt(zmq.SUBSCRIBE, os.urandom(1 << 20))
for i in range(20_000):
    sub.setsockopt(zmq.SUBSCRIBE, f"flood-{i}".encode())
print("done", flush=True)
sys.stdin.read() if False else __import__("time").sleep(600)
"""


def test_subscription_attacks_land_in_the_companion(tmp_path):
    """10 subscriptions with 1 MB topics, then a flood of 20 000 small distinct ones, while a
    lockstep run publishes: every tick reaches the log, no tick is missed, and the loop's
    process does not grow (on main it took +0.5 GB and froze a tick for a second)."""
    endpoint = f"ipc://{tmp_path}/tl"
    log = tmp_path / "a.rtlog"
    quiet = probe(tmp_path, "run", CONFIGS / "step.toml", *OFFLINE_ARGS, "--clock", "lockstep",
                  "--duration", "1", "--log", tmp_path / "quiet.rtlog", "--telemetry", endpoint,
                  stdout=subprocess.DEVNULL)
    assert quiet.wait(timeout=120) == 0
    baseline = probed(tmp_path)["vm_hwm_kb"]
    proc = probe(tmp_path, "run", CONFIGS / "step.toml", *OFFLINE_ARGS, "--clock", "lockstep",
                 "--duration", "60", "--log", log, "--telemetry", endpoint,
                 "--summary", tmp_path / "s.json",
                 "--set", "telemetry.wait_for_subscriber=30", sample="1,11999",
                 stdout=subprocess.DEVNULL)
    # The adversary is a process of its own: libzmq's subscription trie on its side recurses
    # over a topic's bytes, so tearing down 1 MB topics may crash it (never the publisher).
    attacker = subprocess.Popen([PYTHON, "-c", ATTACKER, endpoint], stdout=subprocess.PIPE)
    try:
        assert proc.wait(timeout=180) == 0
    finally:
        attacker.kill()
        attacker.wait()
        proc.kill()
    result = probed(tmp_path)
    first, last = result["samples"]
    # The loop's peak memory, the whole run: within 30 MB of the same run without the attack
    # (main's single process: +500 MB, taken before the first tick).
    assert result["vm_hwm_kb"] - baseline < 30_000, (result, baseline)
    assert last["vm_hwm_kb"] - first["vm_hwm_kb"] < 20_000, result
    timing = json.loads((tmp_path / "s.json").read_text())["timing"]
    assert timing["missed"] == 0 and timing["overruns"] == 0
    assert consecutive_ticks(read_log(log)) == 12000


def test_sigkill_of_the_loop_process_leaves_every_tick_that_reached_the_driver(tmp_path):
    """A lockstep run (the companion a few thousand ticks behind) killed with SIGKILL: the
    companion drains the ring and the log has every tick whose driver.write returned (all but
    at most the one tick in flight between the driver and the ring), notes the loss, and the
    companion exits by itself."""
    log = tmp_path / "killed.rtlog"
    ticks_path = tmp_path / "ticks"
    fd = os.open(ticks_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        proc = probe(tmp_path, "run", CONFIGS / "step.toml", *OFFLINE_ARGS, "--clock", "lockstep",
                     "--duration", "600", "--log", log, ticks_fd=fd,
                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    finally:
        os.close(fd)
    try:
        deadline = time.monotonic() + 120
        while ticks_path.stat().st_size < 8 * 5000 and time.monotonic() < deadline:
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
        deadline = time.monotonic() + 60
        while companions_of(str(log)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not companions_of(str(log)), "the companion did not end by itself"
    finally:
        proc.kill()
        kill_companions(str(log))
    data = ticks_path.read_bytes()
    reached = struct.unpack(f"<{len(data) // 8}q", data[:len(data) // 8 * 8])
    assert list(reached) == list(range(len(reached)))
    run = read_log(log)
    n = consecutive_ticks(run)
    assert len(reached) <= n + 1 and n <= len(reached), (n, len(reached))
    assert [e["event"] for e in run.events] == ["loop_lost"]
    assert run.end["exit_reason"] == "loop_lost" and run.end["ticks"] == n


@pytest.mark.realtime
def test_a_full_ring_stops_the_run_with_exit_8(tmp_path):
    """The companion stopped (SIGSTOP) under a realtime run with a 0.1 s ring: the ring fills
    (or the loop's watch of the companion trips first) and the run stops safely with exit 8
    naming the stopped companion, instead of blocking; the loop writes the log's rest."""
    log = tmp_path / "full.rtlog"
    proc = subprocess.Popen([PYTHON, "-m", "rtloop", "run", str(CONFIGS / "step.toml"),
                             *OFFLINE_ARGS,
                             "--clock", "realtime", "--duration", "60", "--log", str(log),
                             "--summary", str(tmp_path / "s.json"), "--ring-seconds", "0.1"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not companions_of(str(log)) and time.monotonic() < deadline:
            time.sleep(0.02)
        companion = companions_of(str(log))[0]
        while (not log.exists() or log.stat().st_size < 20_000) and time.monotonic() < deadline:
            time.sleep(0.02)
        os.kill(companion, signal.SIGSTOP)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        kill_companions(str(log))
    assert proc.returncode == ExitCode.LOG, err
    assert "the companion process is stopped (SIGSTOP)" in err, err
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["exit_reason"] == "log" and summary["ticks"] < 12000
    # every tick that ran: the ring kept what the companion had read but not written
    run = read_log(log)
    assert run.intact and len(run.data) == summary["ticks_run"], run.problems()
    assert run.end["exit_code"] == 8


@pytest.mark.realtime
def test_curve_on_control_and_telemetry_at_once_and_a_handshake_flood(tmp_path):
    """CURVE on both channels (one ZAP authenticator in the companion): both answer allowed
    clients; 300 handshakes with unknown keys meanwhile never reach the loop's process (one
    thread, no socket there while it happens), and the channel answers after them."""
    from rtloop.runner.control_channel import request
    from rtloop.system.security import CurveClient, generate_keys, secure_client

    keys, allowed = tmp_path / "keys", tmp_path / "allowed"
    server_public, server_secret = generate_keys(keys, "robot")
    client_public, client_secret = generate_keys(keys, "lab")
    allowed.mkdir()
    (allowed / "lab.key").write_bytes(client_public.read_bytes())
    curve = f'{{secret_key="{server_secret}", allowed_clients="{allowed}"}}'
    control, telemetry = f"ipc://{tmp_path}/ctl", f"ipc://{tmp_path}/tl"
    proc = probe(tmp_path, "run", CONFIGS / "step.toml", *OFFLINE_ARGS, "--clock", "realtime",
                 "--duration", "30", "--no-log", "--control", control, "--telemetry", telemetry,
                 "--set", f"control.curve={curve}", "--set", f"telemetry.curve={curve}",
                 sample=",".join(str(k) for k in range(20, 6000, 20)),
                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    good = CurveClient(str(client_secret), str(server_public))
    ctx = zmq.Context.instance()
    sub = ctx.socket(zmq.SUB)
    flood = []
    try:
        deadline, status = time.monotonic() + 60, None
        while status is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                status = request(control, {"op": "status"}, 500, good)
            except TimeoutError:
                pass
        assert status is not None and status["ok"], proc.poll()
        sub.setsockopt(zmq.LINGER, 0)
        secure_client(sub, good)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(telemetry)
        assert sub.poll(10_000) and sub.recv_multipart()[0] == b"rtloop"
        before = request(control, {"op": "status"}, 5000, good)["value"]["tick"]
        for _ in range(300):  # unknown client keys: each a CURVE handshake ZAP refuses
            stranger = ctx.socket(zmq.REQ)
            stranger.setsockopt(zmq.LINGER, 0)
            public, secret = zmq.curve_keypair()
            stranger.curve_secretkey, stranger.curve_publickey = secret, public
            stranger.curve_serverkey = zmq.auth.load_certificate(str(server_public))[0]
            stranger.connect(control)
            stranger.send(msgpack.packb({"op": "stop"}))
            flood.append(stranger)
        time.sleep(1.0)
        after = request(control, {"op": "status"}, 5000, good)["value"]["tick"]
        assert request(control, {"op": "stop"}, 5000, good)["ok"]  # only ours stops it
        out, err = proc.communicate(timeout=60)
    finally:
        for s in flood + [sub]:
            s.close()
        proc.kill()
    assert proc.returncode == ExitCode.INTERRUPTED, err
    assert "stopped by the control channel" in err
    samples = probed(tmp_path)["samples"]
    assert [s for s in samples if before <= s["tick"] <= after]  # seen during the flood
    for s in samples:
        assert s["threads"] == ["MainThread"] and len(s["tasks"]) == 1 and not s["sockets"], s


@pytest.mark.realtime
def test_a_set_through_the_companion_reaches_the_loop_at_a_tick_boundary(tmp_path):
    """``rtloop set`` on a running ``rtloop run --control``: the companion parses and prepares
    the change (rtloop.core.changes), the loop takes its plain-number records from the in-ring at a
    tick boundary; from that tick on the voltage follows the new gains, and the log holds the
    request (key, value) and the tick it was applied at, under one change number."""
    from rtloop.runner.control_channel import request

    control, log = f"ipc://{tmp_path}/ctl", tmp_path / "set.rtlog"
    proc = subprocess.Popen([PYTHON, "-m", "rtloop", "run", str(CONFIGS / "step.toml"),
                             *OFFLINE_ARGS,
                             "--clock", "realtime", "--duration", "60", "--log", str(log),
                             "--control", control], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline, status = time.monotonic() + 60, None
        while status is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                status = request(control, {"op": "status"}, 500)
            except TimeoutError:
                pass
        while request(control, {"op": "status"})["value"]["tick"] < 5:  # a change mid-run
            time.sleep(0.02)
        reply = request(control, {"op": "set", "key": "joints.joint1.controller.K",
                                  "value": "[80.0, 18.0]"}, 5000)
        assert reply == {"ok": True, "value": [80.0, 18.0], "tick": reply["tick"]}
        refused = request(control, {"op": "set", "key": "joints.joint1.vmax", "value": "3"})
        assert not refused["ok"] and "vmax cannot change" in refused["error"]
        start = request(control, {"op": "status"})["value"]["tick"]
        while request(control, {"op": "status"})["value"]["tick"] < start + 20:
            time.sleep(0.02)
        assert request(control, {"op": "stop"})["ok"]
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == ExitCode.INTERRUPTED, err
    run = read_log(log)
    (asked,) = [e for e in run.events if e["event"] == "request"]
    (applied,) = [e for e in run.events if e["event"] == "set"]
    assert asked["key"] == "joints.joint1.controller.K" and asked["value"] == [80.0, 18.0]
    assert applied["change"] == asked["change"] and applied["tick"] >= asked["tick"]
    assert applied["tick"] == reply["tick"]  # the reply says when the loop applied it
    c = {n: run.columns.index(f"joint1.{n}") for n in ("position", "velocity", "nu",
                                                     "voltage_command")}
    # the row of the applied tick, by its time (a realtime run may have skipped grid points, so
    # a row's index need not be its tick)
    ticks = [round(row[0] / run.header["period"]) for row in run.data]
    k = ticks.index(applied["tick"])
    assert k >= 1  # there is a row before the change to compare with
    for row in run.data[k:k + 10]:
        assert row[c["voltage_command"]] == pytest.approx(
            -80 * row[c["position"]] - 18 * row[c["velocity"]] + 80 * row[c["nu"]])
    before = run.data[k - 1]
    assert before[c["voltage_command"]] != pytest.approx(
        -80 * before[c["position"]] - 18 * before[c["velocity"]] + 80 * before[c["nu"]])


@pytest.mark.realtime
def test_a_dead_companion_stops_the_run_with_exit_8_and_says_so(tmp_path):
    """SIGKILL of the companion mid-run (realtime, 0.2 s ring): the loop finds the ring full,
    sees why, and stops safely with exit 8 naming the companion, instead of running on with
    nothing written."""
    log = tmp_path / "orphan.rtlog"
    proc = subprocess.Popen([PYTHON, "-m", "rtloop", "run", str(CONFIGS / "step.toml"),
                             *OFFLINE_ARGS,
                             "--clock", "realtime", "--duration", "60", "--log", str(log),
                             "--ring-seconds", "0.2"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while (not log.exists() or log.stat().st_size < 20_000) and time.monotonic() < deadline:
            time.sleep(0.02)
        os.kill(companions_of(str(log))[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == ExitCode.LOG, err
    assert "the companion process ended (killed by signal 9)" in err


def test_a_run_that_cannot_start_leaves_no_companion_and_says_why_in_one_line(tmp_path):
    """The control endpoint is taken: the companion says so in its ready line, the session
    stops it and removes what it made; one line, exit 9 (an endpoint in use), no log
    written."""
    busy = zmq.Context.instance().socket(zmq.REP)
    busy.bind("tcp://127.0.0.1:*")
    taken = busy.getsockopt_string(zmq.LAST_ENDPOINT)
    log = tmp_path / "never.rtlog"
    try:
        proc = subprocess.run([PYTHON, "-m", "rtloop", "run", str(CONFIGS / "step.toml"),
                               *OFFLINE_ARGS,
                               "--log", str(log), "--control", taken,
                               "--telemetry", f"ipc://{tmp_path}/tl"],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
    finally:
        busy.close(0)
    assert proc.returncode == ExitCode.ENDPOINT, proc.stderr
    assert "cannot open the control channel" in proc.stderr and "not starting" in proc.stderr
    assert proc.stderr.count("\n") == 1 and not log.exists()
    assert not companions_of(str(log))


def test_the_log_header_holds_the_validated_settings(tmp_path):
    """The header keeps the raw TOML and the settings the run used, defaults filled in."""
    from runs import run_cli

    run = run_cli("step.toml", tmp_path, "run.duration=0.1", "joints.joint1.vmax=10.0")
    settings = run.log.header["settings"]
    joint = settings["joints"]["joint1"]
    assert joint["vmax"] == 10.0 and joint["controller_kind"] == "rac"
    assert joint["plausibility_window"] == 20 and settings["driver_kind"] == "inprocess"
    assert settings["run"]["period"] == 0.005 and settings["run"]["clock"] == "lockstep"
    assert run.log.header["config"]["joints"]["joint1"]["vmax"] == 10.0


def test_every_set_answered_ok_is_applied_and_logged_even_racing_a_stop(tmp_path):
    """128 sets (of the reference) from four clients at once while a fifth stops a run of the
    daq driver: each set answered is either ok (then the log holds its request and the loop's
    ``set``, at the reply's tick) or refused with the reason (the run ended first); none is
    answered ok and lost (97 of 128 were applied on main). Sets sent once the run has ended
    find no channel (a timeout)."""
    import threading

    from rtloop.runner.control_channel import request

    control, log = f"ipc://{tmp_path}/ctl", tmp_path / "race.rtlog"
    proc = subprocess.Popen([PYTHON, "-m", "rtloop.tools.cli", "run", str(CONFIGS / "step.toml"),
                             *OFFLINE_ARGS, "--clock", "realtime", "--duration", "60",
                             "--set", 'driver.kind="daq"', "--log", str(log),
                             "--control", control],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    replies: dict[float, dict] = {}
    lost: list[float] = []
    try:
        deadline, status = time.monotonic() + 120, None
        while (status is None or status["value"]["tick"] < 5) and time.monotonic() < deadline \
                and proc.poll() is None:
            try:
                status = request(control, {"op": "status"}, 500)
            except TimeoutError:
                pass
            time.sleep(0.02)
        assert status is not None and status["value"]["tick"] >= 5, proc.poll()

        def client(first: int) -> None:
            for i in range(first, 128, 4):
                level = (i + 1) / 1000  # a hold: cheap to prepare, so many meet the stop
                try:
                    replies[level] = request(control, {
                        "op": "set", "key": "joints.joint1.reference",
                        "value": f'{{kind = "hold", value = {level}}}'}, 3_000)
                except TimeoutError:  # the run has ended: no channel any more
                    lost.append(level)
                    return
        clients = [threading.Thread(target=client, args=(n,)) for n in range(4)]
        for c in clients:
            c.start()
        while len(replies) < 48 and any(c.is_alive() for c in clients):
            time.sleep(0.001)
        assert request(control, {"op": "stop"}, 10_000)["ok"]
        for c in clients:
            c.join(120)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == ExitCode.INTERRUPTED, err
    assert len(replies) >= 48 and len(replies) + len(lost) <= 128, (len(replies), lost)
    run = read_log(log)
    asked = {e["value"]["value"]: e for e in run.events if e["event"] == "request"}
    applied = {e["change"]: e for e in run.events if e["event"] == "set"}
    for level, reply in replies.items():
        if reply["ok"]:
            assert level in asked, (level, reply)
            change = asked[level]["change"]
            assert change in applied, (level, reply)
            assert reply["tick"] == applied[change]["tick"]
        else:
            assert "the run ended" in reply["error"] or "try again" in reply["error"], reply
            assert level not in asked or asked[level]["change"] not in applied
    assert sum(reply["ok"] for reply in replies.values()) >= 48


def descendants(pid: int) -> dict[int, list[bytes]]:
    """Every live descendant of ``pid``, with its command line."""
    parent: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parent[int(entry.name)] = int((entry / "stat").read_bytes().rsplit(b")", 1)[1]
                                              .split()[1])
            except (OSError, ValueError, IndexError):
                continue
    ours, grew = {pid}, True
    while grew:
        grew = False
        for child, ppid in parent.items():
            if ppid in ours and child not in ours:
                ours.add(child)
                grew = True
    found = {}
    for child in ours - {pid}:
        with contextlib.suppress(OSError):
            found[child] = (Path("/proc") / str(child) / "cmdline").read_bytes().split(b"\0")
    return found


def alive(pid: int) -> bool:
    try:
        return not (Path("/proc") / str(pid) / "stat").read_bytes().rsplit(b")", 1)[1] \
            .split()[0] == b"Z"
    except OSError:
        return False


@pytest.mark.parametrize("when", ["starting", "running"])
def test_sigterm_of_a_run_leaves_no_process_and_nothing_in_dev_shm(tmp_path, when):
    """SIGTERM of `rtloop run` while its companion waits (for a telemetry subscriber, as it
    waited on a FIFO) or while it runs (the daq driver's emulator child over shm): the run ends
    with exit 130 and leaves no process (companion, emulator child) and no /dev/shm entry (its
    rings, the child's link file); the companion was left orphaned, blocked, and the rings
    stayed."""
    log = tmp_path / "term.rtlog"
    argv = [PYTHON, "-m", "rtloop.tools.cli", "run", str(CONFIGS / "step.toml"), *OFFLINE_ARGS,
            "--log", str(log), "--telemetry", f"ipc://{tmp_path}/tl"]
    if when == "starting":
        argv += ["--set", "telemetry.wait_for_subscriber=120"]
    else:
        argv += ["--clock", "realtime", "--duration", "600", "--set", 'driver.kind="daq"']
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        def shm_entries(children: dict[int, list[bytes]]) -> list[Path]:
            """The rings' folder (the companion's --dir), the child's link file."""
            owned = {Path(a.decode()) for argv in children.values() for a in argv
                     if a.startswith(b"/dev/shm/rtloop-run-")}  # (its config is in it)
            owned = [p for p in owned if p.parent == Path("/dev/shm")]
            return owned + [Path("/dev/shm") / f"rtloop-link-{Path(a.decode()).parent.name}"
                            for argv in children.values() for a in argv
                            if b"rtloop-emulator-" in a and a.endswith(b".toml")]

        deadline, wanted = time.monotonic() + 120, 1 if when == "starting" else 2
        while time.monotonic() < deadline and proc.poll() is None:
            children = descendants(proc.pid)
            owned = shm_entries(children)
            if len(owned) == wanted and all(p.exists() for p in owned):
                break
            time.sleep(0.05)
        if when == "running":
            time.sleep(1.0)  # ticking
        children = descendants(proc.pid)
        owned = shm_entries(children)
        assert any(b"rtloop.runner.companion" in a for a in children.values()), children
        assert len(owned) == wanted and all(p.exists() for p in owned), (owned, children)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        deadline = time.monotonic() + 10
        while any(alive(pid) for pid in children) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        proc.kill()
        for pid in descendants(proc.pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert proc.returncode == ExitCode.INTERRUPTED, err
    assert "stopped by SIGTERM" in err
    assert not [pid for pid in children if alive(pid)], children
    assert not [p for p in owned if p.exists()], owned


@pytest.mark.realtime
@pytest.mark.skipif(os.geteuid() != 0 or len(os.sched_getaffinity(0)) < 2,
                    reason="moving other processes' threads needs root and two CPUs")
def test_a_killed_isolated_run_gives_the_other_processes_their_cpu_back(tmp_path):
    """``[run.realtime] isolate = true`` moves every other process off the loop's CPU; the
    loop's own undo gives the masks back, but a SIGKILL of the loop skips it: the companion,
    which sees its parent die, gives them back (a mask of 0x3 stayed 0x1 for good)."""
    cpus = sorted(os.sched_getaffinity(0))
    loop_cpu = cpus[-1]
    other = subprocess.Popen([PYTHON, "-c", "import time; time.sleep(120)"])
    log = tmp_path / "isolated.rtlog"
    run = subprocess.Popen(
        [PYTHON, "-m", "rtloop.tools.cli", "run", str(CONFIGS / "step.toml"), "--clock",
         "realtime", "--set", 'driver.kind="inprocess"', "--set", "telemetry.enabled=false",
         "--set", f"run.realtime.cpu={loop_cpu}", "--set", "run.realtime.isolate=true",
         "--duration", "120", "--log", str(log)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while loop_cpu in os.sched_getaffinity(other.pid) and time.monotonic() < deadline \
                and run.poll() is None:
            time.sleep(0.05)
        assert loop_cpu not in os.sched_getaffinity(other.pid), "isolate did not move it"
        companions = companions_of(str(log))
        assert companions
        run.kill()
        run.wait(timeout=30)
        deadline = time.monotonic() + 60
        while any(alive(pid) for pid in companions) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(alive(pid) for pid in companions)
        assert os.sched_getaffinity(other.pid) == set(cpus)
    finally:
        for process in (run, other):
            process.kill()
            process.wait(timeout=30)
        kill_companions(str(log))
