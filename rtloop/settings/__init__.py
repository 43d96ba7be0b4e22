"""Declared settings: the helper every table is declared with (:mod:`~rtloop.settings.declare`)
and the tables that the hardware layers read themselves (the rig, the run, the drivers' common
keys, model files, log column names).

A setting is declared once, with its bounds and its doc, and read through
:func:`rtloop.settings.declare.read_setting`. This package sits below the drivers and the
emulator; it imports only :mod:`rtloop.errors`.
"""
