"""The plant interface, enforced with the plugin author's kit (rtloop.testing.check_plant) on
the built-in plants, in each of their forms."""

from __future__ import annotations

import pytest

from rtloop.settings.registry import PLANTS
from rtloop.testing import check_plant

CASES = {
    "identified (62)": ("identified", {}),
    "identified, 3 joints": ("identified", {"joints": 3}),
    "identified, third order": ("identified", {"num": [2.0], "den": [1.0, 6.0, 11.0, 6.0]}),
    "identified, state space": ("identified", {"A": [[0.0, 1.0], [0.0, -24.15]],
                                               "B": [0.0, 1.91], "C": [1.0, 0.0]}),
    "identified, from rest at 0.3 rad": ("identified", {"initial_position": 0.3}),
    "arm, 1 link": ("arm", {}),
    "arm, 2 links": ("arm", {"links": 2}),
    "arm, with inductance": ("arm", {"inductance": [0.002]}),
    "arm, Coulomb friction": ("arm", {"coulomb_friction": [0.01]}),
}


@pytest.mark.parametrize("case", CASES)
def test_every_plant_passes_the_plugin_authors_kit(case):
    kind, table = CASES[case]
    check_plant(PLANTS.load(kind), table)
