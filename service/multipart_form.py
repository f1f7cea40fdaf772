"""The multipart form of ``POST /register``, built from the JSON request so the two cannot drift.

Every field of ``RegisterRequest`` is a form field of the same name, type and
description, except the two clouds: ``source`` and ``target`` are file parts (the file
carries what ``PointArray``'s ``data``, ``dtype``, ``count`` and ``compression`` say in
JSON), and each of ``PointArray``'s other fields becomes ``source_<name>`` /
``target_<name>`` (``source_origin``...). A field added to the JSON request (an initial
guess, say) is a form field from then on, with no change here.

Text parts are read as the field's type says: a text field (profile, solver) as the
string itself, a boolean as true / false / 1 / 0 (any case: generated clients write
Python's ``True``), any other field (a list, a matrix) as JSON (``[1.5, 0, 0]``).
"""

from __future__ import annotations

import json
from typing import Any, Mapping, Sequence

from pydantic import BaseModel, ConfigDict, Field, create_model

from .schemas import PointArray, RegisterRequest

__all__ = ["CLOUD_FIELDS", "FILE_CARRIES", "RegisterUpload", "UploadOptions", "FormFieldError", "form_field_names", "max_text_parts",
           "read_form_fields"]

#: the request fields that are clouds: file parts in the form
CLOUD_FIELDS: tuple[str, ...] = ("source", "target")
#: what a file says by itself, so the form has no field for it
FILE_CARRIES = frozenset({"data", "dtype", "count", "compression"})

_FILE_HELP = {
    "source": "source cloud file: .ply, .pcd, .npy, KITTI .bin, .las or .laz (by extension, else sniffed)",
    "target": "target cloud file, as `source`",
}


def _text_fields() -> dict[str, tuple[Any, Any]]:
    """(annotation, FieldInfo) of every non-file form field, from the JSON models."""
    fields: dict[str, tuple[Any, Any]] = {}
    for name, info in RegisterRequest.model_fields.items():
        if name in CLOUD_FIELDS:
            for sub, sub_info in PointArray.model_fields.items():
                if sub not in FILE_CARRIES:
                    fields[f"{name}_{sub}"] = (sub_info.annotation, sub_info)
        else:
            fields[name] = (info.annotation, info)
    return fields


# the JSON request's own configuration (unknown fields refused, its strictness)
_FORBID = ConfigDict(**{**RegisterRequest.model_config, "extra": "forbid"})
#: the form's text fields, validated as the JSON request validates them
UploadOptions: type[BaseModel] = create_model("UploadOptions", __config__=_FORBID, **_text_fields())
#: the whole form, for the OpenAPI document (parsed by hand in service/api/registration.py)
RegisterUpload: type[BaseModel] = create_model(
    "RegisterUpload", __config__=_FORBID,
    **{name: (bytes, Field(json_schema_extra={"format": "binary"}, description=_FILE_HELP[name]))
       for name in CLOUD_FIELDS},
    **_text_fields(),
)
RegisterUpload.__doc__ = ("`POST /register` (or `/register/upload`) as multipart/form-data: two cloud files and "
                          "the JSON request's other fields as text parts (JSON values for non-text fields)")


def max_text_parts() -> int:
    """The most text parts a valid form has: one per field, or one per element of an
    array field with a bounded length (``maxItems``)."""
    n = 0
    for schema in _SCHEMAS.values():
        arrays = [o for o in schema.get("anyOf", [schema]) if o.get("type") == "array"]
        n += max([int(o.get("maxItems", 1)) for o in arrays] or [1])
    return n


def form_field_names() -> tuple[str, ...]:
    """Every part name the form accepts, files first."""
    return (*CLOUD_FIELDS, *UploadOptions.model_fields)


def _is_text(schema: Mapping[str, Any]) -> bool:
    """Whether a field's JSON schema admits only strings (and null)."""
    options = schema.get("anyOf", [schema])
    kinds = [o for o in options if o.get("type") != "null"]
    return bool(kinds) and all(o.get("type") == "string" for o in kinds)


def _is_bool(schema: Mapping[str, Any]) -> bool:
    return any(o.get("type") == "boolean" for o in schema.get("anyOf", [schema]))


def _is_array(schema: Mapping[str, Any]) -> bool:
    return any(o.get("type") == "array" for o in schema.get("anyOf", [schema]))


_SCHEMAS = UploadOptions.model_json_schema()["properties"]
_TEXT = {name: _is_text(s) for name, s in _SCHEMAS.items()}
_BOOL = {name: _is_bool(s) for name, s in _SCHEMAS.items()}
_ARRAY = {name: _is_array(s) for name, s in _SCHEMAS.items()}
# the spellings of a form checkbox, curl and generated clients (Python's str(True))
_BOOL_WORDS = {"true": True, "1": True, "false": False, "0": False}


def _value(name: str, text: str) -> Any:
    text = text.strip()
    if text == "null":  # an optional field sent as JSON's null: the field's default
        return None
    if _TEXT.get(name, True):
        return text
    if _BOOL.get(name) and text.lower() in _BOOL_WORDS:
        return _BOOL_WORDS[text.lower()]
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text  # validation then names the field and says what it expects


def read_form_fields(values: Mapping[str, Sequence[str]]) -> BaseModel:
    """The text parts (name -> the values of its parts) as a validated ``UploadOptions``.

    An array field takes one part holding a JSON array, or one part per element (OpenAPI's
    default for arrays in a form: ``source_origin=1.5`` three times); any other field takes
    one part. Blank parts are left out.

    Raises:
        FormFieldError: several parts for a field that takes one.
        ValidationError: a value of the wrong type or out of its bounds (the caller maps
            it to 422 naming the field).
    """
    data: dict[str, Any] = {}
    for name, texts in values.items():
        texts = [t for t in texts if t.strip()]
        if not texts:
            continue
        if len(texts) > 1:
            if not _ARRAY.get(name):
                raise FormFieldError(name, f"{name}: give one value, not {len(texts)}")
            data[name] = [_value(name, t) for t in texts]
        else:
            data[name] = _value(name, texts[0])
    return UploadOptions.model_validate(data)


class FormFieldError(ValueError):
    """A form field given in a way the form does not take; ``field`` names it."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field
