"""Strict parsing of form fields and query parameters, shared by the routes.

- Numbers: a form field or query parameter arrives as text, and Python's own parsing (which
  pydantic's lax mode uses) reads ``1_0`` as 10, ``0x10``-like forms are refused only by
  accident, and ``inf``/``nan`` pass as floats. `PLAIN_DECIMAL` and `PLAIN_INTEGER` accept plain
  decimal numbers only (``47.37``, ``-8``, ``1e-05``; surrounding spaces allowed), anything
  else is a 422 naming the field. Already-typed values (JSON numbers) pass unchanged.
  Use: ``Annotated[float, Form(ge=-90, le=90), PLAIN_DECIMAL]``.
- Repeated fields: a multipart body with two ``image`` parts (or two ``lat``) would
  silently keep the last one; `reject_repeated_fields` makes it a 422 instead.
"""

from __future__ import annotations

import re
from typing import Any

from fastapi import Depends, Request
from pydantic import BeforeValidator

from app.exceptions import InvalidInputError

_DECIMAL = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_INTEGER = re.compile(r"[+-]?\d+")


def _plain(pattern: re.Pattern[str], what: str):
    def check(value: Any) -> Any:
        if isinstance(value, str) and not pattern.fullmatch(value.strip()):
            raise ValueError(f"must be {what}, got {value!r}")
        return value

    return check


#: Put in a float field's ``Annotated[...]`` after its ``Form``/``Query``: a plain decimal
#: number only (no ``_``, ``inf``, ``nan``, hex). (A marker, not an ``Annotated`` alias: nested
#: inside another ``Annotated`` it would hide the field's bounds from the OpenAPI schema.)
PLAIN_DECIMAL = BeforeValidator(_plain(_DECIMAL, "a plain decimal number"))
#: The same for an int: plain decimal digits only (no ``_``).
PLAIN_INTEGER = BeforeValidator(_plain(_INTEGER, "a whole number in decimal digits"))


async def reject_repeated_fields(request: Request) -> None:
    """422 when a form field (the image included) appears more than once in the body."""
    form = await request.form()  # parsed once per request: this is the route's own form
    seen: set[str] = set()
    repeated: list[str] = []
    for name, _ in form.multi_items():
        if name in seen and name not in repeated:
            repeated.append(name)
        seen.add(name)
    if repeated:
        raise InvalidInputError(
            f"field {repeated[0]} was sent more than once; send each field once "
            f"(repeated: {', '.join(repeated)})",
            field=repeated[0],
        )


SingleFieldsDep = Depends(reject_repeated_fields)
