"""A test rig for the emulated CiA 402 drive: the drive served by a thread on python-can's
virtual bus, ``canopen``'s client and a sniffer on the same bus (tests/test_cia402_*.py)."""

from __future__ import annotations

import itertools
import os
import threading
import time
from pathlib import Path

import can
import canopen

from emulator.cia402_drive import Cia402Emulator, DriveParams, DriveSetup
from emulator.plant import ArmParams, IdentifiedParams, make_plant
from rtloop.wire import cia402 as co

ROOT = Path(__file__).resolve().parents[1]
EDS = ROOT / "rtloop" / "wire" / "cia402.eds"
H = 0.0005
PERIOD = 0.005
NODE = 5
_channels = itertools.count()


class Rig:
    """One emulated drive served by a thread, canopen's client and a sniffer on one bus."""

    def __init__(self, lockstep: bool = True, plant: str = "identified", node_id: int = NODE,
                 params: DriveParams | None = None, setup: DriveSetup | None = None) -> None:
        self.channel = f"test-402-{os.getpid()}-{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.sniffer = can.Bus(interface="virtual", channel=self.channel)
        model = make_plant(plant, IdentifiedParams() if plant == "identified" else ArmParams(), H)
        self.emu = Cia402Emulator(self.bus, model, [setup or DriveSetup(node_id=node_id)],
                                  params or DriveParams(), H, PERIOD if lockstep else None)
        self.drive = self.emu.drives[0]
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.emu.run, args=(self.stop,), daemon=True)
        self.thread.start()
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.05  # its thread's wake-up: a quick disconnect
        self.network.connect(interface="virtual", channel=self.channel)
        self.node = self.network.add_node(node_id, str(EDS))
        self.node.sdo.RESPONSE_TIMEOUT = 1.0

    def frames(self, wait: float = 0.0) -> list[can.Message]:
        """What the bus carried: every frame within ``wait`` s, then those still queued."""
        out: list[can.Message] = []
        deadline = time.monotonic() + wait
        while (left := deadline - time.monotonic()) > 0:
            msg = self.sniffer.recv(left)
            if msg is not None:
                out.append(msg)
        msg = self.sniffer.recv(0.0)
        while msg is not None:
            out.append(msg)
            msg = self.sniffer.recv(0.0)
        return out

    def read(self, index: int, subindex: int = 0, signed: bool = False) -> int:
        return co.upload(self.node, index, subindex, signed)

    def write(self, index: int, subindex: int, value: int, bits: int, signed: bool = False):
        co.download(self.node, index, subindex, value, bits, signed)

    def state(self) -> str:
        return co.state_of(self.read(co.STATUSWORD))

    def controlword(self, value: int) -> str:
        self.write(co.CONTROLWORD, 0, value, 16)
        return self.state()

    def sync(self, n: int = 1) -> None:
        for _ in range(n):
            syncs = self.emu.stats["syncs"]
            self.network.send_message(co.SYNC, b"")
            deadline = time.monotonic() + 2.0
            while self.emu.stats["syncs"] == syncs and time.monotonic() < deadline:
                time.sleep(0.0005)

    def raw_sdo(self, data: bytes) -> bytes | None:
        """One SDO request by hand; the drive's answer (None: none within 0.5 s)."""
        self.frames()
        self.network.send_message(co.SDO_RX + self.drive.node_id, data)
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            for m in self.frames(0.05):
                if m.arbitration_id == co.SDO_TX + self.drive.node_id:
                    return bytes(m.data)
        return None

    def enable(self, mode: int) -> None:
        self.write(co.MODES_OF_OPERATION, 0, mode, 8, signed=True)
        for cw in (co.SHUTDOWN, co.SWITCH_ON, co.ENABLE_OPERATION):
            self.write(co.CONTROLWORD, 0, cw, 16)
        assert self.state() == co.OPERATION_ENABLED

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.network.disconnect()
        self.sniffer.shutdown()
        self.bus.shutdown()


def emcys(frames, node_id=NODE):
    return [co.decode_emcy(m.data) for m in frames if m.arbitration_id == co.EMCY + node_id]


def map_cycle(node, mode=co.CYCLIC_SYNCHRONOUS_VELOCITY, transmission=co.SYNCHRONOUS):
    """The cyclic mapping by canopen's own PdoMap.save (an independent implementation of the
    procedure)."""
    node.rpdo.read()
    node.tpdo.read()
    for pdo, objects in ((node.rpdo[1], co.command_pdo(mode).objects),
                         (node.tpdo[1], co.STATUS_PDO.objects),
                         (node.tpdo[2], co.MOTION_PDO.objects)):
        pdo.clear()
        for index, subindex, _, _ in objects:
            pdo.add_variable(index, subindex)
        pdo.trans_type = transmission if pdo in (node.rpdo[1],) else co.SYNCHRONOUS
        pdo.enabled = True
    node.rpdo[1].save()
    node.tpdo[1].save()
    node.tpdo[2].save()


def cycle(r: Rig, n: int, cw: int, target: int, mode: int = co.CYCLIC_SYNCHRONOUS_VELOCITY):
    layout = co.command_pdo(mode).layout
    for _ in range(n):
        r.network.send_message(0x200 + NODE, layout.pack(cw, target))
        r.sync()
