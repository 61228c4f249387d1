"""One exception root for everything fgcloud reports to a user.

Library code raises these; only the CLI turns them into exit codes. Every message names the
file (or option) and the problem, so that it reads as a one-line error on its own.
"""

from __future__ import annotations


class FgcloudError(Exception):
    """Root of every error fgcloud raises on purpose. Exit code 2 in the CLI."""

    exit_code = 2


class InputError(FgcloudError):
    """An input file is missing, unreadable, corrupt, truncated or of an unsupported format."""


class OutputError(FgcloudError):
    """An output cannot be written: it exists (without --force), it is an input, or its folder is missing."""


class OptionError(FgcloudError):
    """An option value is invalid; the message lists what would be valid."""


class RegistryError(OptionError):
    """A name was looked up in a registry (samplers, models) and is not there."""


class ImplausibleLabels(FgcloudError):
    """``segment --strict``: the predicted classes disagree with the cloud's own evidence (the collapse guard)."""

    exit_code = 3
