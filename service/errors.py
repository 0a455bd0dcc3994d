"""The API's error bodies, documented once and used by every route.

- ``{"detail": "..."}`` (:class:`ErrorOut`) for 400 (a Host the service does not serve),
  401, 403 (an Origin it does not allow), 404, 409 and 413;
- ``{"detail": [{"loc": [...], "msg": "...", "type": "..."}]}`` (:class:`ValidationErrorOut`)
  for every 422: pydantic's own shape, whether the request failed the schema or a check the
  schema cannot state (a dataset that does not fit its task). ``loc`` names the field.

A reference to something that does not exist (a dataset id in a job, a server path to
import) is a 404 and one that conflicts with what exists (a dataset of another task) a 409:
the request itself is well formed.
"""

from __future__ import annotations

from fastapi import HTTPException
from pydantic import BaseModel, ConfigDict, Field


class ErrorOut(BaseModel):
    detail: str = Field(description="What was wrong, in words.")


class FieldError(BaseModel):
    model_config = ConfigDict(extra="allow")
    loc: list[str | int] = Field(description="The field: e.g. ['body', 'learner', 'hidden'].")
    msg: str
    type: str
    ctx: dict | None = Field(None, description="More, e.g. every problem of a dataset.")


class ValidationErrorOut(BaseModel):
    detail: list[FieldError]


def invalid(loc: list[str | int], msg: str, **ctx) -> HTTPException:
    """A 422 in pydantic's shape, naming the field at ``loc`` (``["body", "datasets", 0]``)."""
    item: dict = {"loc": loc, "msg": msg, "type": "value_error"}
    if ctx:
        item["ctx"] = ctx
    return HTTPException(422, [item])


def responses(*codes: int) -> dict:
    """The OpenAPI ``responses`` of these error statuses."""
    out = {}
    for code in codes:
        model = ValidationErrorOut if code == 422 else ErrorOut
        out[code] = {"model": model, "description": DESCRIPTIONS[code]}
    return out


DESCRIPTIONS = {
    400: "The Host header names no host this service serves.",
    401: "Missing or wrong bearer token.",
    403: "The request's Origin is not allowed.",
    404: "No such job, dataset, file or referenced resource.",
    409: "It conflicts with the state of what it refers to.",
    413: "The request body is over the limit.",
    422: "A field is invalid; loc names it.",
}
COMMON = (400, 403, 404, 409, 413, 422)
"""What any route can answer (the HTTP guards answer 400, 403 and 413 before it runs)."""
