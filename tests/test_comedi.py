"""The comedi driver and its ctypes layer, as far as a machine without a card allows.

What runs here: the real libcomedi (Debian's libcomedi0, where installed) is loaded, its
declared signatures are checked against comedilib.h, its own ``comedi_to_phys`` /
``comedi_from_phys`` are compared with ours and with the emulator's for every code of every
range of the PCL-818L (and a 16-bit card's), ``comedi_open`` refuses what is not a comedi
device, and ``rtloop run`` with ``driver.kind = "comedi"`` ends in one line with the exit code
of a driver error (no library, no device, not a device) or of a config error (lockstep).
What needs a real card: reading and writing codes, the DIO enable and ready lines.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
from runs import OFFLINE_ARGS

from drivers import comedilib
from rtloop.tools.cli import main
from rtloop.wire.daq import comedi_from_phys as emulator_from_phys
from rtloop.wire.daq import comedi_to_phys as emulator_to_phys

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
HEADER = Path("/usr/include/comedilib.h")

needs_library = pytest.mark.skipif(not comedilib.available(),
                                   reason="libcomedi0 is not installed")

# comedi's pcl818 driver, board pcl818l: range_pcl818l_l_ai (the default), range_pcl818l_h_ai
# (option [4] = 1 or 10), the D/A's range_unipolar5 / range_unipolar10; and a 16-bit card's
# bipolar ranges (ni_pcimio's range_ni_M_ai_628x, for instance, starts at +-10 V).
PCL818L_RANGES = [(-5.0, 5.0), (-2.5, 2.5), (-1.25, 1.25), (-0.625, 0.625),
                  (-10.0, 10.0), (0.0, 5.0), (0.0, 10.0)]
SIXTEEN_BIT_RANGES = [(-10.0, 10.0), (-0.2, 0.2)]


def same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


@needs_library
@pytest.mark.parametrize(("maxdata", "ranges"), [(4095, PCL818L_RANGES),
                                                 (65535, SIXTEEN_BIT_RANGES)])
def test_to_phys_equals_comedilib_to_the_bit_for_every_code_of_every_range(maxdata, ranges):
    lib = comedilib.load()
    for lo, hi in ranges:
        rng = comedilib.Range(lo, hi)
        struct = rng.as_struct()
        for code in range(maxdata + 1):
            theirs = lib.comedi_to_phys(code, struct, maxdata)
            assert same(comedilib.to_phys(code, rng, maxdata), theirs), (lo, hi, code)
            assert same(emulator_to_phys(code, lo, hi, maxdata), theirs), (lo, hi, code)
        assert math.isnan(lib.comedi_to_phys(0, struct, maxdata))  # out of range: NaN
        assert math.isnan(lib.comedi_to_phys(maxdata, struct, maxdata))


@needs_library
@pytest.mark.parametrize(("lo", "hi"), PCL818L_RANGES)
def test_from_phys_equals_comedilib_at_every_code_and_between(lo, hi):
    lib = comedilib.load()
    rng = comedilib.Range(lo, hi)
    struct = rng.as_struct()
    lsb = (hi - lo) / 4095
    volts = [lo + k * lsb / 2 for k in range(-20, 2 * 4095 + 21)]  # codes, half-codes, beyond
    volts += [lo - 1e9, hi + 1e9, lo, hi, math.nextafter(lo, -math.inf)]
    for v in volts:
        theirs = lib.comedi_from_phys(v, struct, 4095)
        assert comedilib.from_phys(v, rng, 4095) == theirs, v
        assert emulator_from_phys(v, lo, hi, 4095) == theirs, v


def test_to_phys_is_comedilibs_operation_order_not_an_algebraic_rewrite():
    """``raw (hi - lo) / maxdata + lo`` (the order main had) differs from comedilib's in the
    last bit for 864 of the +-5 V range's codes; the emulator's must not."""
    rng = comedilib.Range(-5.0, 5.0)
    rewritten = [c for c in range(1, 4095)
                 if c * 10.0 / 4095 - 5.0 != comedilib.to_phys(c, rng, 4095)]
    assert len(rewritten) > 100  # the trap is real...
    assert all(emulator_to_phys(c, -5.0, 5.0, 4095) == comedilib.to_phys(c, rng, 4095)
               for c in rewritten)  # ...and the emulator does not fall into it


def test_from_phys_refuses_nan_rather_than_returning_the_d_a_bottom():
    with pytest.raises(ValueError):
        comedilib.from_phys(math.nan, comedilib.Range(0.0, 10.0), 4095)


def _ctype(declaration: str) -> object:
    """The ctypes type of one C declaration of comedilib.h (a parameter with or without its
    name, or a return type)."""
    c = comedilib.ctypes
    text = declaration.replace("*", " * ").replace("const ", "")
    words = text.split()
    pointer = "*" in words
    words = [w for w in words if w != "*"]
    if len(words) > 1 and words[-1] not in ("int", "lsampl_t", "double") \
            and words[-2] != "enum":
        words = words[:-1]  # drop the parameter's name
    base = " ".join(words)
    if pointer:
        return {"comedi_t": c.c_void_p, "char": c.c_char_p, "lsampl_t": c.POINTER(c.c_uint),
                "unsigned int": c.POINTER(c.c_uint),
                "comedi_range": c.POINTER(comedilib.ComediRange)}[base]
    if base.startswith("enum "):
        return c.c_int
    return {"int": c.c_int, "unsigned int": c.c_uint, "lsampl_t": c.c_uint,
            "double": c.c_double}[base]


@pytest.mark.skipif(not HEADER.exists(), reason="comedilib.h (libcomedi-dev) is not installed")
def test_the_declared_signatures_are_comedilib_h_s():
    header = re.sub(r"/\*.*?\*/", "", HEADER.read_text(), flags=re.S)
    header = re.sub(r"SWIG_\w+\((\w+)\)", r"\1", header)
    header = " ".join(header.split())
    for name, (restype, argtypes) in comedilib._SIGNATURES.items():
        match = re.search(rf"(?:^|[;}}])\s*([\w\s\*]+?)\s*\b{name}\s*\(([^)]*)\)\s*;", header)
        assert match, f"{name} is not in {HEADER}"
        ret, args = match.group(1), match.group(2).strip()
        params = [] if args in ("", "void") else args.split(",")
        assert [_ctype(a) for a in params] == argtypes, name
        assert _ctype(ret.split("EXPORT")[-1]) == restype, name


@needs_library
def test_comedi_open_refuses_what_is_not_a_comedi_device():
    lib = comedilib.load()
    assert not lib.comedi_open(b"/dev/null")  # a character device, but no comedi ioctls
    assert "ioctl" in comedilib.last_error(lib)
    assert not lib.comedi_open(b"/nonexistent/comedi0")


def _run(tmp_path: Path, capsys, *overrides: str, clock: str = "realtime") -> tuple[int, str]:
    args = ["run", str(CONFIGS / "step.toml"), *OFFLINE_ARGS,
            "--clock", clock, "--duration", "0.05",
            "--log", str(tmp_path / "run.rtlog"), "--set", "driver.kind=comedi",
            "--set", "run.realtime.priority=0", "--set", "run.realtime.mlockall=false",
            "--set", "run.realtime.cpu_dma_latency=false"]
    for o in overrides:
        args += ["--set", o]
    code = main(args)
    return code, capsys.readouterr().err


@needs_library
def test_a_run_without_the_device_ends_in_one_line_exit_3(tmp_path, capsys):
    code, err = _run(tmp_path, capsys, 'driver.comedi.device="/dev/comedi_absent"')
    assert code == 3
    assert "no comedi device /dev/comedi_absent" in err and "comedi_config" in err
    assert "Traceback" not in err


@needs_library
def test_a_run_on_what_is_not_a_comedi_device_ends_in_one_line_exit_3(tmp_path, capsys):
    code, err = _run(tmp_path, capsys, 'driver.comedi.device="/dev/null"')
    assert code == 3 and "comedi_open(/dev/null) failed: Inappropriate ioctl" in err


def test_a_run_without_the_library_says_how_to_install_it_exit_3(tmp_path, capsys):
    code, err = _run(tmp_path, capsys, 'driver.comedi.library="/nonexistent/libcomedi.so.0"')
    assert code == 3
    assert "not installed" in err and "apt-get install libcomedi0" in err
    assert "Traceback" not in err


def test_lockstep_on_a_real_card_is_refused_before_anything_opens(tmp_path, capsys):
    # the device is absent: had anything been opened, the error would be the driver's (3)
    code, err = _run(tmp_path, capsys, 'driver.comedi.device="/dev/comedi_absent"',
                     clock="lockstep")
    assert code == 2
    assert "run.clock" in err and "lockstep" in err and "realtime" in err


@pytest.mark.parametrize(("key", "value"), [
    ("device", '"/etc/passwd"'), ("device", '"relative/comedi0"'), ("aref", '"floating"'),
    ("ai_subdevice", "99"),
])
def test_bad_keys_name_the_key(tmp_path, capsys, key, value):
    code, err = _run(tmp_path, capsys, f"driver.comedi.{key}={value}")
    assert code == 2 and f"driver.comedi.{key}" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("key", ["pot_channels", "pot_gain", "tacho_range", "amplifier_offset",
                                 "supply", "enable_bit", "ready_bit"])
def test_the_calibration_is_the_rig_s_not_a_second_copy_in_the_driver_table(tmp_path, capsys,
                                                                           key):
    """The wiring and calibration are written once, in [rig]: the comedi table that once held
    its own copy refuses them, naming [rig]."""
    value = "[1]" if key.endswith("channels") else "1"
    code, err = _run(tmp_path, capsys, f"driver.comedi.{key}={value}")
    assert code == 2 and f"driver.comedi.{key}" in err
    assert "written once, in [rig]" in err


def test_the_driver_converts_with_each_joint_s_rig_calibration():
    """What the comedi driver will read and write with: the rig's per-joint wiring and
    calibration, the same values the emulated card is built from."""
    from drivers import make_driver
    from rtloop.config.schema import load_config

    config = load_config(CONFIGS / "two_link.toml", [
        'driver.kind="comedi"', 'run.clock="realtime"',
        "rig.joints.elbow.pot_channel=7", "rig.joints.elbow.pot_gain=-2.0",
        "rig.joints.shoulder.amplifier_gain=3.0", "rig.enable_bit=2"])
    driver = make_driver(config)
    shoulder, elbow = config.rig.joints
    assert driver.pot == [shoulder.pot_channel, 7] and driver.ao == [0, 1]
    assert [j.pot_gain for j in driver.joints] == [shoulder.pot_gain, -2.0]
    assert driver.joints[0].amplifier_gain == 3.0 and driver.rig.enable_bit == 2
