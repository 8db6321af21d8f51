"""Errors the command line reports as one line with exit code 2."""


class InputError(ValueError):
    """Bad user input: a missing file, a wrong unit, a malformed array.

    The message names the problem and the fix; the CLI prints it on one line and exits with 2.
    """


class NoGraspError(InputError):
    """The holding hand found no stable grasp of the object: ``explore`` refuses the run (exit 2);
    ``evaluate`` counts the trial as a failure at every budget and goes on."""
