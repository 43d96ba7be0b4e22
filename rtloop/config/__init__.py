"""The config schema: a file (or a dict) read into one validated config
(:mod:`~rtloop.config.schema`), over the registries of the kinds it names.

It may import the drivers, the controllers and signals, the emulator's config and the layers
below; never the core, the runner or the tools.
"""
