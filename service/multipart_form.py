"""The multipart form of ``POST /register``, built from the JSON request so the two cannot drift.

Every field of ``RegisterRequest`` is a form field of the same name, type and
description, except the two clouds: ``source`` and ``target`` are file parts (the file
carries what ``PointArray``'s ``data``, ``dtype``, ``count`` and ``compression`` say in
JSON), and each of ``PointArray``'s other fields becomes ``source_<name>`` /
``target_<name>`` (``source_origin``...). A field added to the JSON request (an initial
guess, say) is a form field from then on, with no change here.

Text parts are read as the field's type says (``MultipartForm.read``): a text field
(profile, solver) as the string itself, a boolean as true / false / 1 / 0 (any case:
generated clients write Python's ``True``), ``null`` as the field's default, anything
else as JSON (``[1.5, 0, 0]``); an array field also takes one part per element (OpenAPI's
default form encoding of arrays).
"""

from __future__ import annotations

import json
from typing import Any, Mapping, Sequence

from pydantic import BaseModel, ConfigDict, Field, create_model

from .schemas import PointArray, RegisterRequest

__all__ = [
    "CLOUD_FIELDS",
    "FILE_CARRIES",
    "FormFieldError",
    "MultipartForm",
    "REGISTER_FORM",
    "RegisterUpload",
    "UploadOptions",
    "form_field_names",
    "max_text_parts",
    "read_form_fields",
]

#: the request fields that are clouds: file parts in the form
CLOUD_FIELDS: tuple[str, ...] = ("source", "target")
#: what a file says by itself, so the form has no field for it
FILE_CARRIES = frozenset({"data", "dtype", "count", "compression"})
# the spellings of a form checkbox, of curl, and of generated clients (Python's str(True))
_BOOL_WORDS = {"true": True, "1": True, "false": False, "0": False}


class FormFieldError(ValueError):
    """A form field given in a way the form does not take; ``field`` names it."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def _kinds(schema: Mapping[str, Any]) -> set[str]:
    """The JSON types a field's schema admits, null left out."""
    return {o.get("type", "object") for o in schema.get("anyOf", [schema])} - {"null"}


class MultipartForm:
    """The form of a JSON request model whose ``cloud_fields`` are ``cloud`` models.

    Attributes:
        options_model: the text fields, validated with the request's own configuration
            (unknown fields refused, its strictness).
        upload_model: the whole form (files and text fields), for the OpenAPI document.
        field_names: every part name, files first.
        max_text_parts: the most text parts a valid form has (one per field, or one per
            element of an array field of bounded length).
    """

    def __init__(
        self,
        request: type[BaseModel],
        cloud: type[BaseModel],
        cloud_fields: Sequence[str] = CLOUD_FIELDS,
        file_help: Mapping[str, str] | None = None,
    ) -> None:
        texts: dict[str, tuple[Any, Any]] = {}
        for name, info in request.model_fields.items():
            if name in cloud_fields:
                for sub, sub_info in cloud.model_fields.items():
                    if sub not in FILE_CARRIES:
                        texts[f"{name}_{sub}"] = (sub_info.annotation, sub_info)
            else:
                texts[name] = (info.annotation, info)
        config = ConfigDict(**{**request.model_config, "extra": "forbid"})
        self.cloud_fields = tuple(cloud_fields)
        self.options_model: type[BaseModel] = create_model(f"{request.__name__}FormFields", __config__=config, **texts)
        files = {
            name: (bytes, Field(json_schema_extra={"format": "binary"}, description=(file_help or {}).get(name)))
            for name in cloud_fields
        }
        self.upload_model: type[BaseModel] = create_model("RegisterUpload", __config__=config, **files, **texts)
        self.field_names: tuple[str, ...] = (*self.cloud_fields, *texts)
        self._schemas = self.options_model.model_json_schema()["properties"]
        self.max_text_parts = sum(
            max([int(o.get("maxItems", 1)) for o in s.get("anyOf", [s]) if o.get("type") == "array"] or [1])
            for s in self._schemas.values()
        )

    def _value(self, name: str, text: str) -> Any:
        text = text.strip()
        kinds = _kinds(self._schemas.get(name, {"type": "string"}))
        if text == "null":  # an optional field sent as JSON's null: the field's default
            return None
        if kinds == {"string"}:
            return text
        if "boolean" in kinds and text.lower() in _BOOL_WORDS:
            return _BOOL_WORDS[text.lower()]
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            return text  # validation then names the field and says what it expects

    def read(self, values: Mapping[str, Sequence[str]]) -> BaseModel:
        """The text parts (name -> the values of its parts) as a validated ``options_model``.

        Blank parts are left out.

        Raises:
            FormFieldError: several parts for a field that takes one.
            ValidationError: a value of the wrong type or out of its bounds (the caller
                maps it to 422 naming the field).
        """
        data: dict[str, Any] = {}
        for name, texts in values.items():
            texts = [t for t in texts if t.strip()]
            if not texts:
                continue
            if len(texts) > 1:
                if "array" not in _kinds(self._schemas.get(name, {})):
                    raise FormFieldError(name, f"{name}: give one value, not {len(texts)}")
                data[name] = [self._value(name, t) for t in texts]
            else:
                data[name] = self._value(name, texts[0])
        return self.options_model.model_validate(data)


#: the form of ``POST /register`` and ``/register/upload``
REGISTER_FORM = MultipartForm(
    RegisterRequest,
    PointArray,
    file_help={
        "source": "source cloud file: .ply, .pcd, .npy, KITTI .bin, .las or .laz (by extension, else sniffed)",
        "target": "target cloud file, as `source`",
    },
)
RegisterUpload = REGISTER_FORM.upload_model
RegisterUpload.__doc__ = (
    "`POST /register/upload` (and `/register`) as multipart/form-data: two cloud files and "
    "the JSON request's other fields as text parts"
)
UploadOptions = REGISTER_FORM.options_model


def form_field_names() -> tuple[str, ...]:
    """Every part name of the /register form, files first (``REGISTER_FORM.field_names``)."""
    return REGISTER_FORM.field_names


def max_text_parts() -> int:
    """``REGISTER_FORM.max_text_parts``."""
    return REGISTER_FORM.max_text_parts


def read_form_fields(values: Mapping[str, Sequence[str]]) -> BaseModel:
    """``REGISTER_FORM.read``."""
    return REGISTER_FORM.read(values)
