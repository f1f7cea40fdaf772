"""The multipart/form-data body of ``POST /register``, parsed as it streams in.

python-multipart's streaming parser (the one Starlette uses) with this route's rules
instead of Starlette's generic form handling (which spools files to disk, takes a part
without a filename for a text field, and reports a missing closing boundary as a
missing field):

- the file parts (``source``, ``target``) are files with or without a filename (a
  filename only helps to detect the format); their bytes stay in memory, already paid
  for by the request's memory reservation;
- text parts hold at most ``MAX_TEXT_BYTES`` each, UTF-8, and are returned as text by
  name (a name may come several times: array fields, ``service.multipart_form``);
- a part of any other name is 422 ``unknown_field`` as soon as its headers are in, a
  file given twice is 422 ``validation_error``;
- more than ``max_parts`` parts, a part without a form-data name, a part header over
  ``MAX_PART_HEADER_BYTES``, and a body that ends before the closing boundary are 400
  ``invalid_multipart``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import AsyncIterator

from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header

from .errors import ApiError

__all__ = ["Upload", "Form", "read_form", "MAX_TEXT_BYTES", "MAX_PART_HEADER_BYTES"]

MAX_TEXT_BYTES = 4096
MAX_PART_HEADER_BYTES = 8192


@dataclass
class Upload:
    """One file part: its filename (None when the part had none) and its bytes."""

    filename: str | None
    data: bytearray = field(default_factory=bytearray)


@dataclass
class Form:
    """The file parts by name, and the text parts by name (in the order they came)."""

    files: dict[str, Upload] = field(default_factory=dict)
    texts: dict[str, list[str]] = field(default_factory=dict)


def _invalid(message: str) -> ApiError:
    return ApiError(400, "invalid_multipart", f"malformed multipart body: {message}")


class _Collector:
    """The parser's callbacks: builds the ``Form`` and enforces the rules above."""

    def __init__(self, file_fields: tuple[str, ...], text_fields: tuple[str, ...], max_parts: int) -> None:
        self.file_fields, self.text_fields, self.max_parts = file_fields, text_fields, max_parts
        self.form = Form()
        self.parts = 0
        self.ended = False
        self._header_field = bytearray()
        self._header_value = bytearray()
        self._headers: dict[bytes, bytes] = {}
        self._target: bytearray | None = None
        self._text_name: str | None = None

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self.part_begin,
            "on_header_field": self.header_field,
            "on_header_value": self.header_value,
            "on_header_end": self.header_end,
            "on_headers_finished": self.headers_finished,
            "on_part_data": self.part_data,
            "on_part_end": self.part_end,
            "on_end": self.end,
        }

    def part_begin(self) -> None:
        self.parts += 1
        if self.parts > self.max_parts:
            raise _invalid(f"more than {self.max_parts} parts (files {', '.join(self.file_fields)} and text fields)")
        self._headers = {}
        self._target = None
        self._text_name = None

    def header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]
        self._check_header_size()

    def header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]
        self._check_header_size()

    def _check_header_size(self) -> None:
        if len(self._header_field) + len(self._header_value) > MAX_PART_HEADER_BYTES:
            raise _invalid(f"a part header is over {MAX_PART_HEADER_BYTES} bytes")

    def header_end(self) -> None:
        self._headers[bytes(self._header_field).strip().lower()] = bytes(self._header_value).strip()
        self._header_field.clear()
        self._header_value.clear()

    def headers_finished(self) -> None:
        kind, options = parse_options_header(self._headers.get(b"content-disposition", b""))
        name_raw = options.get(b"name")
        if kind.lower() != b"form-data" or name_raw is None:
            raise _invalid("a part without 'Content-Disposition: form-data; name=...'")
        name = name_raw.decode("utf-8", "replace")
        if name in self.file_fields:
            if name in self.form.files:
                raise ApiError(422, "validation_error", f"{name}: give one file, not several", name)
            filename = options.get(b"filename")
            upload = Upload(filename.decode("utf-8", "replace") if filename is not None else None)
            self.form.files[name] = upload
            self._target = upload.data
        elif name in self.text_fields:
            self._text_name = name
            self._target = bytearray()
        else:
            shown = name[:64]
            raise ApiError(
                422,
                "unknown_field",
                f"{shown}: unknown form field (expected {', '.join(self.file_fields + self.text_fields)})",
                shown,
            )

    def part_data(self, data: bytes, start: int, end: int) -> None:
        assert self._target is not None
        self._target += memoryview(data)[start:end]
        if self._text_name is not None and len(self._target) > MAX_TEXT_BYTES:
            raise ApiError(
                422,
                "validation_error",
                f"{self._text_name}: a text field holds at most {MAX_TEXT_BYTES} bytes",
                self._text_name,
            )

    def part_end(self) -> None:
        if self._text_name is not None and self._target is not None:
            try:
                self.form.texts.setdefault(self._text_name, []).append(self._target.decode("utf-8"))
            except UnicodeDecodeError:
                raise ApiError(422, "validation_error", f"{self._text_name}: not UTF-8 text", self._text_name) from None
        self._target = None
        self._text_name = None

    def end(self) -> None:
        self.ended = True


async def read_form(
    chunks: AsyncIterator[bytes],
    content_type: str,
    file_fields: tuple[str, ...],
    text_fields: tuple[str, ...],
    max_parts: int,
) -> Form:
    """Parse a multipart/form-data body from its chunks (see the module for the rules).

    Args:
        chunks: the body as it arrives (``service.body_reader.body_chunks``).
        content_type: the request's Content-Type (its ``boundary`` parameter).
        file_fields, text_fields: the part names accepted as files and as text.
        max_parts: the most parts a valid form has.

    Raises:
        ApiError: 400 ``invalid_multipart``; 422 ``unknown_field`` / ``validation_error``.
    """
    _, params = parse_options_header(content_type)
    boundary = params.get(b"boundary")
    if not boundary:
        raise _invalid("the Content-Type has no boundary parameter")
    collector = _Collector(tuple(file_fields), tuple(text_fields), max_parts)
    try:
        parser = MultipartParser(
            boundary, collector.callbacks(), max_header_count=16, max_header_size=MAX_PART_HEADER_BYTES
        )
    except FormParserError as exc:  # a boundary python-multipart refuses (too long...)
        raise _invalid(str(exc)) from None
    async for chunk in chunks:
        try:
            parser.write(chunk)
        except FormParserError as exc:
            raise _invalid(str(exc)) from None
    parser.finalize()
    if not collector.ended:
        raise _invalid("the body ends before the closing boundary (--boundary--); the upload was cut short")
    return collector.form
