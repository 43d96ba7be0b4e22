"""The hardware-in-the-loop side, runnable as its own process (``rtloop emulator CONFIG`` or
``python -m emulator CONFIG``): the rig's physics (:mod:`emulator.plant`,
:mod:`emulator.sensors`, :mod:`emulator.output`), the PCL-818L-style card behind its link
(:mod:`emulator.daq_card`, :mod:`emulator.server`) and the VESC drives behind a socketcand
server (:mod:`emulator.can_drive`, :mod:`emulator.can_server`). Like real hardware it knows
nothing of the controller: it reads its part of the run's config (:mod:`emulator.config`) and
speaks its link's protocol (:mod:`rtloop.wire`)."""
