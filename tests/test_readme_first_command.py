"""The README's first command, as written, from a fresh clone in a fresh virtual environment:
it spawns the emulator process, runs on the realtime clock and publishes every tick on the
default telemetry endpoint, where a plain pyzmq + msgpack subscriber receives them.

The run binds the default endpoint (tcp://127.0.0.1:9872), which other runs and test processes
on this machine may hold; so it runs in a network namespace of its own (``unshare -rn``, an
unprivileged user namespace), where 127.0.0.1:9872 is its own. Slow (a ``pip install`` of the
clone); it runs in the suite all the same.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

SUBSCRIBER = textwrap.dedent("""\
    # A plain subscriber, nothing of rtloop: the README's client, and a look at the processes.
    import json, os, sys, time
    import msgpack, zmq

    sub = zmq.Context().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"rtloop")
    sub.setsockopt(zmq.RCVHWM, 100000)
    sub.connect("tcp://127.0.0.1:9872")
    messages, children, ended, start = [], {}, None, time.monotonic()
    while time.monotonic() - start < 90 and (ended is None or time.monotonic() - ended < 0.5):
        if ended is None and os.path.exists(sys.argv[2]):  # the run's pid, once it started
            try:  # ended (gone, or a zombie not yet reaped): what is queued, then stop
                state = open(f"/proc/{open(sys.argv[2]).read().strip()}/stat").read()
                if state.rsplit(")", 1)[1].split()[0] == "Z":
                    ended = time.monotonic()
            except (OSError, IndexError):
                ended = time.monotonic() if open(sys.argv[2]).read().strip() else None
        for pid in filter(str.isdigit, os.listdir("/proc")):  # the emulator child, if any
            try:
                argv = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\\0")
                ppid = int(open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if b"emulator" in argv and b"--exit-with-parent" in argv:
                children[pid] = {"ppid": ppid, "argv": [a.decode() for a in argv if a]}
        if sub.poll(20):
            while True:
                try:
                    topic, payload = sub.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    break
                m = msgpack.unpackb(payload)
                messages.append({"seq": m["seq"], "t": m["t"],
                                 "position": m["joint1"]["position"]})
    json.dump({"messages": messages, "children": children}, open(sys.argv[1], "w"))
""")


def _readme_first_command() -> str:
    """The first line of a code block in the README's set-up that runs rtloop."""
    readme = (ROOT / "README.md").read_text()
    setup = readme[readme.index("## Set-up"):]
    blocks = re.findall(r"^```\w*\n(.*?)^```$", setup, re.M | re.S)
    command = next(line.strip() for block in blocks for line in block.splitlines()
                   if "rtloop run" in line)
    assert command == "pip install -e . && rtloop run configs/step.toml"
    return command


def _own_network_namespace() -> list[str]:
    probe = subprocess.run(["unshare", "-rn", "sh", "-c", "ip link set lo up"],
                           capture_output=True) if shutil.which("unshare") else None
    if probe is None or probe.returncode != 0:
        pytest.fail("this test needs `unshare -rn` (unprivileged user and network namespaces) "
                    "and `ip`, to keep the default telemetry port private")
    return ["unshare", "-rn"]


@pytest.mark.slow
def test_the_readme_first_command_from_a_fresh_clone_runs_the_mission(tmp_path):
    command = _readme_first_command()
    install, run = (part.strip() for part in command.split("&&"))
    namespace = _own_network_namespace()
    sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.strip()
    clone = tmp_path / "rtloop"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    subprocess.run(["git", "checkout", "-q", sha], cwd=clone, check=True)
    subprocess.run([sys.executable, "-m", "venv", str(clone / ".venv")], check=True)
    bin_dir = clone / ".venv" / "bin"
    env = {"PATH": f"{bin_dir}:/usr/sbin:/usr/bin:/sbin:/bin", "HOME": str(tmp_path),
           "LANG": "C.UTF-8"}
    # the first half as written, with the machine's network (pip may look at its index)
    done = subprocess.run(["sh", "-c", install], cwd=clone, env=env, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    # the second half as written, with a short --duration, beside a plain subscriber
    (tmp_path / "sub.py").write_text(SUBSCRIBER)
    script = (f"ip link set lo up && {{ python {tmp_path / 'sub.py'} {tmp_path / 'sub.json'} "
              f"{tmp_path / 'run.pid'} & "
              f"sleep 1; {run} --duration 1 > {tmp_path / 'run.out'} 2>&1 & echo $! > "
              f"{tmp_path / 'run.pid'}; wait; }}")
    done = subprocess.run([*namespace, "sh", "-c", script], cwd=clone, env=env,
                          capture_output=True, text=True, timeout=300)
    out = (tmp_path / "run.out").read_text()
    assert done.returncode == 0, out + done.stderr
    rtloop_pid = int((tmp_path / "run.pid").read_text())
    seen = json.loads((tmp_path / "sub.json").read_text())

    # the emulator ran as a child process of the run
    children = [c for c in seen["children"].values() if c["ppid"] == rtloop_pid]
    assert children and "emulator" in children[0]["argv"], seen["children"]
    first = next(line for line in out.splitlines() if line.startswith("driver "))
    match = re.fullmatch(r"driver daq \(emulator process pid (\d+) spawned for the run\), "
                         r"plant identified, clock realtime \(paced at the period\), "
                         r"period 5 ms", first)
    assert match and int(match.group(1)) in {int(p) for p in seen["children"]}, out
    # on the realtime clock: the real-time set-up and the lateness are reported
    assert "telemetry: tcp://127.0.0.1:9872 topic 'rtloop'" in out
    assert re.search(r"^  wake-up lateness p50 ", out, re.M), out
    # (a loaded machine may overrun: the policy skips grid points, so maybe fewer than 200)
    assert re.search(r"^  \d+ ticks, \d\.\d+ s simulated, \d+\.\d+ s wall \(realtime\)$", out,
                     re.M), out
    # and the subscriber received the ticks, in order, at the 5 ms grid
    messages = seen["messages"]
    seqs = [m["seq"] for m in messages]
    # (PUB/SUB may lose the first few before the connection and the last few at the close:
    # what arrives is consecutive)
    assert len(seqs) >= 150 and seqs == list(range(seqs[0], seqs[0] + len(seqs))), seqs[:5]
    assert seqs[-1] <= 199
    grid = [m["t"] / 0.005 for m in messages]  # on the 5 ms grid, forward (skips allowed)
    assert all(abs(g - round(g)) < 1e-6 for g in grid) and grid == sorted(set(grid))
    assert messages[0]["t"] >= messages[0]["seq"] * 0.005 - 1e-12
    # the run log went to runs/ of the current directory, the README's rule
    logs = list((clone / "runs").glob("step-*.rtlog"))
    assert len(logs) == 1 and out.rstrip().endswith(f"next: rtloop plot runs/{logs[0].name}")
