"""Example Roundtable plugin package: registers the ``gaussian_fourier`` encoder."""


def roundtable_plugin() -> str:
    """Entry point called by Roundtable at start-up: register components, return config dir."""
    from roundtable_gaussian_fourier import encoder  # noqa: F401  (registers on import)

    return "pkg://roundtable_gaussian_fourier.conf"
