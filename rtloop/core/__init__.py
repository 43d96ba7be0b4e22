"""The real-time core: what runs at every tick, in the loop's own process.

:mod:`~rtloop.core.loop` (a tick's data flow in one function), :mod:`~rtloop.core.clock` (the
realtime and lockstep clocks and the timing policy), :mod:`~rtloop.core.timing` (per-phase
statistics), :mod:`~rtloop.core.envelope` and :mod:`~rtloop.core.safety` (the safety envelope and
its latch), :mod:`~rtloop.core.ring` (the shared-memory rings to the companion) and
:mod:`~rtloop.core.changes` (run-time changes applied at a tick boundary).

Code here must stay real-time safe: no allocation-heavy work, no blocking call and no I/O but the
driver's on the per-tick path. It may import the config schema, the controllers, the drivers'
base and the layers below them; never :mod:`rtloop.runner` or :mod:`rtloop.tools`.
"""
