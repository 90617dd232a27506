"""Exceptions raised for bad user input."""


class InputError(ValueError):
    """Bad user input: the message names the offending key and what is allowed.

    Commands turn it into one line on stderr and exit status 2.
    """


def assignments(text: str | None) -> list[tuple[str, str, str | None]]:
    """The items of ``NAME=VALUE,NAME=VALUE`` as (item, name, value text), blanks stripped from the
    name and empty items skipped; the value text is None for an item without ``=``. The callers check
    names and values and word their own errors (``--set``, gains, ``--bounds``)."""
    out = []
    for item in (text or "").split(","):
        item = item.strip()
        if item:
            name, sep, raw = item.partition("=")
            out.append((item, name.strip(), raw if sep else None))
    return out
