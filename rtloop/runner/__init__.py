"""The run's orchestration: the processes and links around the real-time loop.

:mod:`~rtloop.runner.session` starts a run (the loop's process, its companion, the emulator
child), :mod:`~rtloop.runner.companion` drains the rings into the run log, telemetry and the
control channel, :mod:`~rtloop.runner.runlog` is the log's format, :mod:`~rtloop.runner.telemetry`
and :mod:`~rtloop.runner.control_channel` the two sockets, :mod:`~rtloop.runner.progress` the
terminal line.

It may import the core and everything below it; never :mod:`rtloop.tools`.
"""

# ``--ring-seconds`` (``SessionOptions.ring_seconds``): seconds of ticks the ring to the companion
# holds; here, not in the session, so that the command line reads it without importing a run.
RING_SECONDS = 10.0
RING_SECONDS_BOUNDS = (0.1, 3600.0)
