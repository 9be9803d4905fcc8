"""The project's own exceptions for input a user can fix.

Every error a user can cause (a malformed trajectory or annotation, unparseable model output, a
run folder made with other settings) is a ``UserInputError``: its message says what is wrong and
what to do, in one line. The command line prints that line and exits with status 2; anything else
that escapes is a bug and keeps its traceback.
"""

from __future__ import annotations


class UserInputError(ValueError):
    """Input that cannot be used as given; the message names it and says what is allowed."""


class SettingsMismatch(UserInputError):
    """A folder that holds work made with other settings than the ones asked for now.

    Resumable jobs (demos, relabel, pretrain, finetune, run_suite) raise it instead of mixing
    results made two ways; use the same settings, another folder, or delete the old one.
    """


class UnknownName(UserInputError, KeyError):
    """A name (task, preset, policy kind, ...) that is not one of the known ones; the message lists them."""

    __str__ = BaseException.__str__  # the message as written, not quoted as KeyError would


class MissingDependency(UserInputError, ImportError):
    """An optional package a feature needs is not installed; the message says what to install."""


def lookup(table: dict, name, what: str = "name"):
    """``table[name]``, or ``UnknownName`` listing the known names (``what`` says what a name is)."""
    try:
        return table[name]
    except (KeyError, TypeError):
        raise UnknownName(f"unknown {what} {name!r}; use one of {', '.join(map(str, table))}") from None
