"""Caps on a JSON body's structure, checked before pydantic builds anything from it.

Why: pydantic validates a body with a million unknown keys by building a million error
entries, holding the GIL throughout (seconds in which ``/healthz`` cannot answer, and
gigabytes). A registration request has a small, fixed structure: a few dozen keys, array
items and containers per pair, and strings (base64, enum names) that hold none of the
characters ``:`` ``,`` ``{`` ``[``. Counting those characters (a C loop over the bytes)
bounds the number of keys, array items and containers, and with them the nesting depth
and the number of errors validation can produce, whatever the strings hold.
"""

from __future__ import annotations

from .errors import ApiError

__all__ = ["TOKENS_PER_PAIR", "check_json_structure", "bounded"]

#: structural characters of each kind allowed per pair (a full pair uses about 25 commas)
TOKENS_PER_PAIR = 64
_KINDS = ((b":", "object members"), (b",", "commas"), (b"{", "objects"), (b"[", "arrays"))
_MAX_FIELD = 200
_MAX_MESSAGE = 500


def check_json_structure(body: bytes, pairs: int = 1) -> None:
    """Refuse a body with more structure than ``pairs`` registration requests can have.

    Raises:
        ApiError: 400 ``json_too_complex``.
    """
    limit = TOKENS_PER_PAIR * (pairs + 1)
    for char, what in _KINDS:
        n = body.count(char)
        if n > limit:
            raise ApiError(
                400,
                "json_too_complex",
                f"the JSON body has {n} {what} ({char.decode()!r}); a request "
                f"of at most {pairs} pair{'s' if pairs > 1 else ''} has at most {limit}. Unknown keys, "
                "long arrays and deep nesting are refused before validation",
            )


def bounded(err: ApiError) -> ApiError:
    """The same error with its field and message clipped (a key can be megabytes long)."""
    if err.field is not None and len(err.field) > _MAX_FIELD:
        err.field = err.field[:_MAX_FIELD] + "..."
    if len(err.message) > _MAX_MESSAGE:
        err.message = err.message[:_MAX_MESSAGE] + "..."
    return err
