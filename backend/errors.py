"""Domain errors: what a user of the backend did wrong, or what stands in the way, by kind.

The backend raises these for anything a client can cause or fix; the API maps each kind to
one HTTP status in a single table (``app/errors.py``). Any other exception — a bare
``KeyError`` from a dict lookup, a ``ValueError`` from numpy — is a bug and answers 500.

Each kind also subclasses the builtin a Python caller would expect (``NotFound`` is a
``KeyError``, ``Invalid`` a ``ValueError``, ``Conflict`` a ``RuntimeError``), so command-line
code and tests that catch the builtin keep working.
"""

from __future__ import annotations


class DomainError(Exception):
    """Base of the errors a client can cause; ``str(exc)`` is the one-line message for the user."""

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message

    def __str__(self) -> str:
        # KeyError would otherwise quote its message ("'no trial 3'").
        return self.message


class NotFound(DomainError, KeyError):
    """The thing named does not exist (HTTP 404)."""


class Gone(NotFound):
    """The thing existed but was discarded or its files were deleted (HTTP 410)."""


class Invalid(DomainError, ValueError):
    """A value the client sent is not acceptable (HTTP 422); ``field`` names it when known.

    ``location``: where the field was sent (``body``, ``query`` or ``path``), as in the 422's ``loc``.
    """

    def __init__(self, message: str, field: str | None = None, location: str = "body"):
        super().__init__(message)
        self.field = field
        self.location = location


class Conflict(DomainError, RuntimeError):
    """The request clashes with the current state: busy, running, latched, in use (HTTP 409).

    ``details``: extra JSON-able keys for the reply (e.g. ``running``: what holds the robot).
    """

    def __init__(self, message: str, **details):
        super().__init__(message)
        self.details = details


class Unavailable(DomainError, RuntimeError):
    """A device or resource the request needs is not there right now (HTTP 503)."""
