"""User-facing errors: the CLI turns each into one line on stderr and exit code 2."""

_NO_VALUE = object()


class DiffradError(Exception):
    """Bad input or an unsupported scene; the message names the file, shape or parameter."""


class OptionError(DiffradError):
    """A setting's value is wrong. The library names the ``parameter`` (``rays=0: ...``); the
    command line names its flag instead (``--rays 0: ...``), from the same ``detail``."""

    def __init__(self, parameter: str, detail: str, value=_NO_VALUE):
        self.parameter, self.detail, self.value = parameter, detail, value
        given = "" if value is _NO_VALUE else f"={value!r}"
        super().__init__(f"{parameter}{given}: {detail}")

    def with_flag(self, flag: str) -> str:
        return (
            f"{flag} {self.unnamed()}" if self.value is not _NO_VALUE else f"{flag}: {self.detail}"
        )

    def unnamed(self) -> str:
        """The message without the parameter's name: ``VALUE: detail`` or the detail."""
        return self.detail if self.value is _NO_VALUE else f"{self.value}: {self.detail}"


class OptionWarning(UserWarning):
    """A setting the library changed or doubts, named as ``OptionError`` names it: the
    command line shows the flag."""

    def __init__(self, parameter: str, detail: str):
        self.parameter, self.detail = parameter, detail
        super().__init__(f"{parameter}: {detail}")

    def with_flag(self, flag: str) -> str:
        return f"{flag}: {self.detail}"
