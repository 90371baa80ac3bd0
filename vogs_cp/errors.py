"""The base of every typed error that the command line reports as one line, without a traceback."""


class VogsCpError(Exception):
    """A user-facing failure: bad input (bytes, files, flags) or a run that cannot go on.

    The message names the thing and what is wrong with it.
    """
