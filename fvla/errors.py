"""The one exception type that command-line programs turn into a one-line message."""


class FvlaError(Exception):
    """Bad input or configuration: the message says what is wrong and what to do.

    Command-line programs print it on one line and exit with status 2; library callers
    catch it like any other exception.
    """
