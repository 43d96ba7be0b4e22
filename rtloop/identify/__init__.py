"""System identification: the estimator of the identified model (62)
(:mod:`~rtloop.identify.estimator`) and the ``[identify]`` settings
(:mod:`~rtloop.identify.config`).

It may import the config schema and the layers below it; the runner runs it as a sink of the
companion, the tools' ``rtloop identify`` command starts it.
"""
