"""Motion: collision model, planner, time parametrisation, cleaning paths."""
