"""Cell executive: YAML behaviour trees on py_trees."""
