"""What the operating system gives a run: CPUs and scheduling (:mod:`~rtloop.system.process`),
child processes (:mod:`~rtloop.system.launch`), key and file checks
(:mod:`~rtloop.system.security`) and the default endpoints (:mod:`~rtloop.system.endpoints`).

Used by the drivers and the emulator as much as by the run; it imports only
:mod:`rtloop.settings` and :mod:`rtloop.errors`.
"""
