"""Exception hierarchy for sfly-hil.

Every error the project raises on purpose derives from SflyError and carries a
one-line message that says what is wrong and with what (a URL, a path, a
field), so a CLI can print ``str(exc)`` and exit without a traceback.
"""
from __future__ import annotations


class SflyError(Exception):
    """Base class of all project errors. The message is a single line."""


class LinkError(SflyError):
    """A link URL is malformed, or its transport cannot be opened."""
