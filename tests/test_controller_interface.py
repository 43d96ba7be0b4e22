"""The controller interface, enforced over the registry: every kind is a
:class:`rtloop.control.base.Controller` with its registry name, a numeric parameter form that
round-trips, a load that keeps the state, and a refusal of numbers that do not fit."""

from __future__ import annotations

import copy
import math

import pytest
from controller_cases import CASES

from rtloop.control import make_controller
from rtloop.control.base import Controller
from rtloop.settings.registry import CONTROLLERS

PERIOD = 0.005
REQUIRED = ("layout", "encode", "decode", "_load", "reset", "step")


def inputs(n, start=0):
    """A deterministic (reference, position, velocity) sequence that moves every state."""
    return [(0.5 + 0.3 * math.sin(0.05 * k), 0.2 * math.sin(0.03 * k), 0.3 * math.cos(0.04 * k))
            for k in range(start, start + n)]


def drive(controller, n, start=0):
    out = []
    for reference, q, qd in inputs(n, start):
        v = controller.step(reference, q, qd)
        controller.clamp_feedback(max(0.0, abs(v) - 12.0) * (1 if v > 0 else -1))
        out.append((v, controller.desired, *controller.signals()))
    return out


STATE = {"phase", "integral", "aleph_state", "mu_integrals", "mu0_integrals",
         "position", "velocity", "started", "output", "_previous", "_primed"}


def state_of(c):
    """What a controller carries from tick to tick, its parts' (model, filters) included."""
    parts = {"reference_model": getattr(c, "reference_model", None),
             "_velocity": getattr(c, "_velocity", None)}
    parts.update({f"derivative{i}": d for i, d in enumerate(getattr(c, "_derivatives", []))})
    state = {k: copy.deepcopy(v) for k, v in vars(c).items() if k in STATE}
    for name, part in parts.items():
        if part is not None:
            state.update({f"{name}.{k}": v for k, v in vars(part).items() if k in STATE})
    return state


@pytest.fixture(params=sorted(CASES))
def built(request):
    joint = CASES[request.param]().joints[0]
    return joint.controller_kind, joint.controller


def test_every_kind_is_a_controller_named_as_registered(built):
    kind, params = built
    cls = CONTROLLERS.load(kind)
    assert issubclass(cls, Controller) and cls.kind == kind
    for name in REQUIRED:  # the base class's abstract parts are all written
        assert getattr(cls, name) is not getattr(Controller, name), (kind, name)
    c = make_controller(kind, params, PERIOD)
    assert isinstance(c, cls) and c.kind == kind
    assert c.parameter_count == len(c.parameters()) == c.parameter_layout.size
    assert c.parameters() == tuple(cls.encode(params, PERIOD))
    assert c.params == params  # the numeric form decodes to the validated params
    rows = drive(c, 3)
    assert all(len(r) == 2 + len(c.signal_names) for r in rows)
    assert all(math.isfinite(x) for r in rows for x in r)


def test_loading_the_same_numbers_mid_run_changes_nothing(built):
    kind, params = built
    a = make_controller(kind, params, PERIOD)
    drive(a, 200)
    b = copy.deepcopy(a)
    b.load_parameters(b.parameters())
    assert drive(a, 200, 200) == drive(b, 200, 200)  # bumpless, to the last bit


def test_a_load_keeps_the_state_and_takes_the_new_numbers(built):
    kind, params = built
    cls = CONTROLLERS.load(kind)
    c = make_controller(kind, params, PERIOD)
    drive(c, 200)
    state = state_of(c)
    assert state or kind == "forward"  # the reference itself: no state
    new = [v * 1.25 if i < 2 else v for i, v in enumerate(c.parameters())]  # two gains
    c.load_parameters(new)
    assert c.parameters() == tuple(new)
    assert state_of(c) == state  # the state (integrals, model, filters, phase) is kept
    assert c.params == cls.decode(c.parameter_layout.unpack(new))


@pytest.mark.parametrize("damage", ["short", "long", "nan", "inf", "mode"])
def test_numbers_that_do_not_fit_are_refused_and_change_nothing(built, damage):
    kind, params = built
    c = make_controller(kind, params, PERIOD)
    drive(c, 50)
    values = list(c.parameters())
    fields = c.parameter_layout.unpack(values)
    modes = [n for n in ("saturation", "antiwindup", "derivative", "hold_ticks") if n in fields]
    if damage == "mode" and not modes:
        pytest.skip(f"{kind} has no mode codes")
    bads = {"short": [values[:-1]], "long": [values + [1.0]],
            "nan": [values[:1] + [math.nan] + values[2:]],
            "inf": [[math.inf] + values[1:]]}.get(damage, [])
    offsets, i = {}, 0
    for name, n in c.parameter_layout.fields:
        offsets[name], i = i, i + n
    for mode in modes if damage == "mode" else []:  # a code not an integer, or out of range
        for code in (0.5, -1.0, 3.0 if mode != "hold_ticks" else 0.0, 1e300):
            bads.append(values[:offsets[mode]] + [code] + values[offsets[mode] + 1:])
    assert bads
    twin = copy.deepcopy(c)
    for bad in bads:
        with pytest.raises(ValueError):
            c.load_parameters(bad)
    assert c.parameters() == twin.parameters()
    assert drive(c, 20, 50) == drive(twin, 20, 50)


def test_reset_goes_back_to_a_fresh_controller(built):
    kind, params = built
    c = make_controller(kind, params, PERIOD)
    first = drive(c, 100)
    c.reset()
    assert drive(c, 100) == first


def test_pd_gravity_is_its_own_kind_and_pid_keeps_its_name():
    assert CONTROLLERS.load("pd_gravity").kind == "pd_gravity"
    assert CONTROLLERS.load("pid").kind == "pid"


def test_the_clamp_hook_is_clamp_feedback_and_the_old_name_is_gone():
    for cls in map(CONTROLLERS.load, CONTROLLERS.builtins):
        assert callable(cls.clamp_feedback)
        assert not callable(getattr(cls, "saturation", None))  # `saturation` is a mode key only


def test_numbers_beyond_a_declared_bound_are_refused_and_change_nothing(built):
    """A change record meets the bounds of the key it is named after, from the declaration the
    config's parser reads (rtloop.settings.declare.setting): a gain of 1e300, a negative adaptation
    gain, a zero cut-off are refused by the loop's side too, the controller unchanged."""
    from rtloop.settings.declare import declared_keys

    kind, params = built
    c = make_controller(kind, params, PERIOD)
    drive(c, 50)
    values = list(c.parameters())
    declared = declared_keys(c.keys) if c.keys is not None else {}
    offsets, i, bads = {}, 0, []
    for name, n in c.parameter_layout.fields:
        offsets[name], i = i, i + n
        bounds = declared[name].metadata["bounds"] if name in declared else {}
        for key, bound in bounds.items():  # just beyond each bound, in the first element
            v = {"gt": bound, "ge": bound - 1.0, "lt": bound, "le": 2.0 * bound + 1.0}[key]
            bads.append((name, values[:offsets[name]] + [v] + values[offsets[name] + 1:]))
    if kind in ("without_rac", "forward"):
        assert not bads  # K, K0 and the model; the command interface: no bounded key
        return
    checked = {name for name, _ in bads}
    assert checked >= ({"kp", "kd"} if kind.startswith("p") else {"b", "mu_integral"})
    twin = copy.deepcopy(c)
    for name, bad in bads:
        with pytest.raises(ValueError, match=f"{kind}: {name} must be"):
            c.load_parameters(bad)
    assert c.parameters() == twin.parameters()
    assert drive(c, 20, 50) == drive(twin, 20, 50)


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_kind_passes_the_plugin_authors_kit(case):
    """rtloop.testing.check_controller, the contract a plugin's controller is held to, on the
    built-in kinds (their tables as step.toml, or the case, gives them)."""
    from rtloop.testing import check_controller

    table = CASES[case]().raw["joints"]["joint1"]["controller"]
    kind = table["kind"]
    shared = {k: v for k, v in table.items() if k != "kind" and not isinstance(v, dict)
              and kind in ("rac", "without_rac")}  # the kinds that read K, K0
    check_controller(CONTROLLERS.load(kind), table.get(kind, {}), shared=shared)
