"""HTTP answers for the backend's domain errors (one table) and for rejected request bodies.

A domain error (:mod:`tactilab.backend.errors`) becomes the status of its kind. Any other
exception is a bug: it is logged with its traceback and answered 500 without details, so an
internal ``KeyError`` never reads as "not found" to a client.

Validation errors name the field (``loc``) and quote at most :data:`EXCERPT_CHARS` of the
offending input, so a 10 MB body is never echoed back.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from tactilab.backend.errors import Conflict, DomainError, Gone, Invalid, NotFound, Unavailable

log = logging.getLogger("tactilab.api")

STATUS_OF_ERROR: dict[type[DomainError], int] = {
    NotFound: 404,
    Gone: 410,
    Conflict: 409,
    Invalid: 422,
    Unavailable: 503,
}
"""Domain error kind → HTTP status; a subclass takes the status of its nearest listed base."""

EXCERPT_CHARS = 80
"""The most characters of a rejected input a 422 quotes."""


class ErrorOut(BaseModel):
    """The body of every 4xx/5xx except 422: a one-line ``detail``; a 409 may add ``running``."""

    detail: str
    running: dict | None = None


ERROR_DESCRIPTIONS = {
    400: "the body is not text JSON (e.g. not UTF-8)",
    401: "operator token missing or wrong",
    403: "a browser request from another origin",
    404: "no such resource",
    409: "conflicts with what runs now (busy robot, latched e-stop, running job, folder in use)",
    410: "the resource was discarded or its files deleted",
    413: "request body larger than the limit",
    503: "the work cell or a device is not available",
}


def error_responses(*statuses: int) -> dict[int | str, dict]:
    """OpenAPI ``responses`` for the error ``statuses`` a route can answer (422 is FastAPI's own)."""
    return {status: {"model": ErrorOut, "description": ERROR_DESCRIPTIONS[status]} for status in statuses}


def status_of(exc: DomainError) -> int:
    for cls in type(exc).__mro__:
        if cls in STATUS_OF_ERROR:
            return STATUS_OF_ERROR[cls]
    return 500


def excerpt(value: object) -> str:
    """``repr(value)`` cut to :data:`EXCERPT_CHARS` characters (with the full length when cut)."""
    text = repr(value)
    if len(text) <= EXCERPT_CHARS:
        return text
    return f"{text[:EXCERPT_CHARS]}… ({len(text)} characters)"


def domain_error_reply(exc: DomainError) -> JSONResponse:
    status = status_of(exc)
    if isinstance(exc, Invalid):
        loc = [exc.location, exc.field] if exc.field else [exc.location]
        return JSONResponse({"detail": [{"loc": loc, "msg": str(exc), "type": "value_error"}]}, status_code=status)
    details = exc.details if isinstance(exc, Conflict) else {}
    return JSONResponse({"detail": str(exc), **details}, status_code=status)


def validation_reply(exc: RequestValidationError) -> JSONResponse:
    """Pydantic's errors with the input shortened to an excerpt and the context made plain text."""
    errors = []
    for error in exc.errors():
        item = {
            "loc": list(error.get("loc", ())),
            "msg": str(error.get("msg", "invalid")),
            "type": str(error.get("type", "value_error")),
        }
        if "input" in error:
            item["input"] = excerpt(error["input"])
        errors.append(item)
    return JSONResponse({"detail": errors}, status_code=422)


def install_error_handlers(app: FastAPI) -> None:
    """Map domain errors by the table, shorten validation errors, log and hide everything else."""

    @app.exception_handler(DomainError)
    async def domain_error(_request: Request, exc: DomainError) -> JSONResponse:
        return domain_error_reply(exc)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
        return validation_reply(exc)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception) -> JSONResponse:
        log.error("internal error in %s %s", request.method, request.url.path, exc_info=exc)
        return JSONResponse({"detail": "internal server error (logged on the server)"}, status_code=500)
