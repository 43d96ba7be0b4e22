"""A module that raises as it is imported."""

raise ImportError("the demo module cannot be imported on purpose")
