"""The commands and offline tools: the ``rtloop`` command line (:mod:`~rtloop.tools.cli`), plots,
comparison, export (MCAP, Foxglove), the live watcher, bring-up and the identify command.

Nothing below imports this package: the core and the runner never depend on a tool.
"""
