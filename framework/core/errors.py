"""User-facing errors.

Anything a user can cause (a bad config value, a missing file, a video with no face) raises a
subclass of :class:`RoundtableError`. ``python -m framework.run`` prints these as one line naming
the cause and exits non-zero, without a traceback; everything else is a bug and keeps its traceback.
"""


class RoundtableError(Exception):
    """An error caused by the user's input, reported without a traceback."""


class ConfigError(RoundtableError):
    """A config value is missing, of the wrong type, out of range or not finite."""


class RegistryError(ConfigError):
    """An unknown component name, or two providers registering the same name."""


class InputError(RoundtableError):
    """An input file or stream is missing, unreadable, damaged or of another format version."""


class Interrupted(RoundtableError):
    """Ctrl-C stopped the work; the message says what on disk is whole (e.g. the last
    checkpoint's step), instead of a KeyboardInterrupt traceback."""
