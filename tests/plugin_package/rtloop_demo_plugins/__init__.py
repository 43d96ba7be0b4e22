"""A plugin package of one's own, outside rtloop (the tests copy it to a temporary directory
and install it there): one kind of each family, and a controller that fails on purpose."""
