"""Exceptions raised for bad user input."""


class InputError(ValueError):
    """Bad user input: the message names the offending key and what is allowed.

    Commands turn it into one line on stderr and exit status 2.
    """
