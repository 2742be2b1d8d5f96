"""Errors mrgpd raises for bad input.

`InputError` is the one the CLI turns into a one-line message and exit code 2:
it always names the file or field at fault.
"""


class InputError(ValueError):
    """Bad user input: a missing file, a wrong shape or unit, NaNs, an unknown class.

    The message is one line and names the culprit (file path and/or field).
    """
