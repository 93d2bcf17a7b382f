"""User-facing errors: the CLI turns each into one line on stderr and exit code 2."""


class DiffradError(Exception):
    """Bad input or an unsupported scene; the message names the file, shape or parameter."""
