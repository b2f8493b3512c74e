"""Errors that the command-line entry points print as one line instead of a traceback."""


class GralbError(Exception):
    """A user-facing error: bad input (unknown name, wrong shape, corrupt checkpoint, config typo)."""


class WriteError(GralbError):
    """A write that failed (a full disk): what was written before it is whole. The writer threads of a failed
    checkpoint may go on failing, so a command that meets it ends at once after its one line."""


def did_you_mean(name: str, choices) -> str:
    """Return ' (did you mean X?)' for the closest of `choices`, or ''."""
    import difflib

    close = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""
