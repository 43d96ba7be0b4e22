"""What goes over the wire between the drivers and the hardware (real or emulated): the card
link of :mod:`rtloop.wire.daq` and the VESC frames of :mod:`rtloop.wire.vesc`. Both ends import
these modules; they import neither end."""
