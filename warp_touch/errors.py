"""Errors the command line reports as one line with exit code 2."""


class InputError(ValueError):
    """Bad user input: a missing file, a wrong unit, a malformed array.

    The message names the problem and the fix; the CLI prints it on one line and exits with 2.
    """
