"""The emulated CiA 402 drive as a process on a socketcand link (emulator/drive_server.py), as
hardware would be: an independent client, ``canopen``'s own BaseNode402 with the shipped EDS over
python-can's socketcand interface, walks it to Operation Enabled in cyclic synchronous velocity;
rtloop's master (rtloop/wire/cia402.py) opens it, runs it and stops it; a stalled drive (SIGSTOP)
and a drive without its power supply are reported as such. Ephemeral ports, short timeouts."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import canopen
import pytest
from canopen.sdo import SdoAbortedError

from rtloop.wire import cia402 as co

ROOT = Path(__file__).resolve().parents[1]
EDS = ROOT / "rtloop" / "wire" / "cia402.eds"
NODE = 7

CONFIG = """
[run]
period = 0.005
duration = 10.0
clock = "{clock}"

[plant]
kind = "identified"

[joints.joint1]

[emulator.cia402]
supply_voltage = {supply}

[emulator.cia402.joints.joint1]
node_id = {node}
"""


@pytest.fixture
def drive_process(tmp_path):
    """Start ``python -m emulator.drive_server`` on a free port; yields a function that
    starts one and returns (process, port)."""
    procs: list[subprocess.Popen] = []

    def start(clock: str = "realtime", supply: float = 24.0) -> tuple[subprocess.Popen, int]:
        config = tmp_path / f"drive{len(procs)}.toml"
        config.write_text(CONFIG.format(clock=clock, supply=supply, node=NODE))
        proc = subprocess.Popen([sys.executable, "-m", "emulator.drive_server", str(config),
                                 "--kind", "cia402", "--port", "0", "--exit-with-parent"],
                                cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(proc)
        line = proc.stdout.readline()
        ready = json.loads(line)
        assert ready["ready"] is True and ready["kind"] == "cia402", line
        return proc, int(ready["port"])

    yield start
    for proc in procs:
        proc.send_signal(signal.SIGCONT)
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def connect(port: int) -> canopen.Network:
    network = canopen.Network()
    network.connect(interface="socketcand", channel="can0", host="127.0.0.1", port=port,
                    tcp_tune=True)  # TCP_NODELAY, quick ACKs: no 40 ms Nagle stalls
    return network


def test_canopens_own_402_client_walks_the_drive_to_operation_enabled(drive_process):
    _, port = drive_process("realtime")
    network = connect(port)
    try:
        node = canopen.BaseNode402(NODE, str(EDS))
        network.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = 1.0
        # Its state changes wait 0.4 s for each confirmation by default: generous bounds
        # instead, for a loaded machine (each takes two 10 ms cycles here).
        node.TIMEOUT_SWITCH_STATE_SINGLE = 2.0
        node.TIMEOUT_SWITCH_STATE_FINAL = 5.0
        node.TIMEOUT_SWITCH_OP_MODE = 2.0
        node.TIMEOUT_CHECK_TPDO = 1.0
        assert node.sdo[0x1000].raw == 0x00020192  # device type: CiA 402, a servo drive
        with pytest.raises(SdoAbortedError) as missing:
            node.sdo.upload(0x2345, 0)
        assert missing.value.code == 0x06020000  # object does not exist
        node.nmt.state = "PRE-OPERATIONAL"
        # The PDO mapping, by canopen's own PdoMap procedure: stock, the drive has none.
        node.rpdo.read()
        node.tpdo.read()
        assert not any(node.tpdo[n].enabled for n in (1, 2, 3, 4))
        rpdo, tpdo1, tpdo2 = node.rpdo[1], node.tpdo[1], node.tpdo[2]
        for pdo, names in ((rpdo, ("Controlword", "Target velocity")),
                           (tpdo1, ("Statusword", "Position actual value")),
                           (tpdo2, ("Velocity actual value",))):
            pdo.clear()
            for name in names:
                pdo.add_variable(name)
            pdo.trans_type = 1  # synchronous
            pdo.enabled = True
            pdo.save()
        node.setup_402_state_machine(read_pdos=True)
        node.nmt.state = "OPERATIONAL"
        network.sync.start(0.01)
        rpdo.start(0.01)
        node.check_statusword(timeout=1.0)  # the first TPDO
        assert node.state == "SWITCH ON DISABLED"
        node.op_mode = "CYCLIC SYNCHRONOUS VELOCITY"
        assert node.op_mode == "CYCLIC SYNCHRONOUS VELOCITY"
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
        rpdo["Target velocity"].raw = 40_000  # increments/s: 0.51 rad/s at the joint
        time.sleep(0.2)
        first = node.sdo[0x6064].raw
        time.sleep(0.3)
        second = node.sdo[0x6064].raw
        assert second - first > 0.2 * 40_000  # 0x6064 changes at the target velocity
        assert node.tpdo_values[0x6064] > first
        node.state = "SWITCH ON DISABLED"
        assert node.state == "SWITCH ON DISABLED"
    finally:
        network.sync.stop()
        network.disconnect()


def test_rtloops_master_opens_runs_and_stops_the_drive_in_lockstep(drive_process):
    _, port = drive_process("lockstep")
    network = connect(port)
    try:
        node = network.add_node(NODE, str(EDS))
        node.sdo.RESPONSE_TIMEOUT = 1.0
        drive = co.open_drive(network, node, co.DriveConfig(mode=co.CYCLIC_SYNCHRONOUS_VELOCITY,
                                                            cycle=0.005, heartbeat_ms=100))
        assert drive.units == co.Units(4096, 120, 0.2)
        exchange = co.CyclicExchange(network, [drive])
        target = drive.units.velocity_value(0.5)
        for _ in range(200):
            (fb,) = exchange.cycle_once([(co.ENABLE_OPERATION, target)], 1.0)
        assert fb.state == co.OPERATION_ENABLED
        assert drive.units.velocity(fb.velocity) == pytest.approx(0.5, abs=2e-3)
        assert drive.units.position(fb.position) == pytest.approx(0.49, abs=0.02)
        (stop,) = co.safe_stop(exchange, cycles=200, timeout=1.0)
        assert stop.confirmed, stop.reason
        assert co.state_of(stop.statusword) == co.SWITCH_ON_DISABLED
        exchange.close()
    finally:
        network.disconnect()


def test_a_stalled_drive_is_silent_and_its_heartbeat_lost(drive_process):
    proc, port = drive_process("realtime")
    network = connect(port)
    try:
        node = network.add_node(NODE, str(EDS))
        node.sdo.RESPONSE_TIMEOUT = 1.0
        drive = co.open_drive(network, node, co.DriveConfig(heartbeat_ms=20))
        exchange = co.CyclicExchange(network, [drive], heartbeat_timeout=0.2)
        for _ in range(20):
            exchange.cycle_once([(co.ENABLE_OPERATION, 0)], 1.0)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(0.05)
        began = time.monotonic()
        with pytest.raises(co.DriveFault) as info:
            for _ in range(100):
                exchange.cycle_once([(co.ENABLE_OPERATION, 0)], 0.3)
        assert time.monotonic() - began < 10.0  # a fault, not 100 cycles of 0.3 s
        assert "no TPDO" in str(info.value) or "no heartbeat" in str(info.value)
        with pytest.raises(co.DriveFault, match="no heartbeat"):
            time.sleep(0.25)
            exchange.check()
        (stop,) = co.safe_stop(exchange, cycles=5, timeout=0.1)
        assert not stop.confirmed and "silent" in stop.reason
        proc.send_signal(signal.SIGCONT)
    finally:
        network.disconnect()


def test_a_drive_without_its_power_supply_never_leaves_switch_on_disabled(drive_process):
    _, port = drive_process("realtime", supply=0.0)
    network = connect(port)
    try:
        node = network.add_node(NODE, str(EDS))
        node.sdo.RESPONSE_TIMEOUT = 1.0
        with pytest.raises(co.Cia402Error) as info:
            co.open_drive(network, node, co.DriveConfig(timeout=0.2))
        message = str(info.value)
        assert message.startswith(f"node {NODE}: stays in SWITCH ON DISABLED after Shutdown")
        assert "power stage has no supply" in message
    finally:
        network.disconnect()


@pytest.mark.parametrize("kind, table, key", [
    ("cia402", "[emulator.cia402]\nsuply_voltage = 12.0\n", "emulator.cia402.suply_voltage"),
    ("cia402", "[emulator.cia402.joints.joint1]\nnode_id = 200\n",
     "emulator.cia402.joints.joint1.node_id"),
    ("odrive", "[emulator.odrive.joints.joint2]\nnode_id = 1\n", "emulator.odrive.joints"),
])
def test_the_drive_server_names_a_bad_key_and_exits_2(tmp_path, capsys, kind, table, key):
    from emulator import drive_server

    config = tmp_path / "bad.toml"
    config.write_text('[run]\nperiod = 0.005\nduration = 1.0\n[plant]\nkind = "identified"\n'
                      "[joints.joint1]\n" + table)
    assert drive_server.main([str(config), "--kind", kind, "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("emulator: config error:") and key in err and str(config) in err
