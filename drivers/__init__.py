"""Device interfaces, typed data and errors, and the real adapters."""
