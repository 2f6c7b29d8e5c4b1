"""Fault injection: scenario files (spec), the fault types (catalog), the injector and the
journal analysis (match). See docs/faults.md."""
