"""Built-in components. Every module under this package is imported at start-up and registers itself."""
