"""The multipart reader of /register: files with or without a filename, text parts by
name, and the malformed bodies Starlette's form reader took for something else."""

from __future__ import annotations

import pytest

from service.errors import ApiError
from service.uploads import MAX_PART_HEADER_BYTES, MAX_TEXT_BYTES, read_form

pytestmark = pytest.mark.anyio

CT = "multipart/form-data; boundary=BOUNDARY"
FILES, TEXTS = ("source", "target"), ("profile", "refine", "solver", "source_origin")


def part(name: str, data: bytes, filename: str | None = None, extra: str = "") -> bytes:
    disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename is not None else "")
    return f"--BOUNDARY\r\nContent-Disposition: {disp}\r\n{extra}\r\n".encode() + data + b"\r\n"


END = b"--BOUNDARY--\r\n"


async def chunks_of(body: bytes, size: int = 7, seen: list | None = None):
    for i in range(0, len(body), size):
        if seen is not None:
            seen.append(i)
        yield body[i : i + size]


async def read(body: bytes, max_parts: int = 8, **kw):
    return await read_form(chunks_of(body, **kw), CT, FILES, TEXTS, max_parts)


async def test_files_with_and_without_filenames_and_text_parts() -> None:
    blob = bytes(range(256)) * 40  # holds CR, LF and dashes
    body = (
        part("source", blob, "a.ply")
        + part("target", b"ply\nformat ...")  # no filename
        + part("profile", b"outdoor")
        + part("source_origin", b"1.5")
        + part("source_origin", b"0")
        + END
    )
    form = await read(body)
    assert form.files["source"].filename == "a.ply" and bytes(form.files["source"].data) == blob
    assert form.files["target"].filename is None and bytes(form.files["target"].data) == b"ply\nformat ..."
    assert form.texts == {"profile": ["outdoor"], "source_origin": ["1.5", "0"]}


async def test_a_body_without_its_closing_boundary_is_400() -> None:
    for body in (part("source", b"abc", "a.ply"), b"--BOUNDARY\r\nbroken", b""):
        with pytest.raises(ApiError) as info:
            await read(body)
        assert (info.value.status, info.value.code) == (400, "invalid_multipart"), body
        assert "closing boundary" in info.value.message


async def test_an_unknown_part_is_refused_as_soon_as_its_headers_are_in() -> None:
    body = part("colour", b"x" * 10_000) + END
    seen: list[int] = []
    with pytest.raises(ApiError) as info:
        await read(body, seen=seen)
    assert (info.value.status, info.value.code, info.value.field) == (422, "unknown_field", "colour")
    assert max(seen) < 200  # the rest of the body was never read


@pytest.mark.parametrize(
    "body,status,code,field",
    [
        (part("source", b"a", "a") + part("source", b"b", "b") + END, 422, "validation_error", "source"),
        (part("profile", b"x" * (MAX_TEXT_BYTES + 1)) + END, 422, "validation_error", "profile"),
        (part("profile", b"\xff\xfe") + END, 422, "validation_error", "profile"),
        (b"".join(part("refine", b"1") for _ in range(9)) + END, 400, "invalid_multipart", None),
        (
            part("source", b"a", "a", extra="X-Long: " + "y" * MAX_PART_HEADER_BYTES + "\r\n") + END,
            400,
            "invalid_multipart",
            None,
        ),
        (b"--BOUNDARY\r\nContent-Type: text/plain\r\n\r\nno name\r\n" + END, 400, "invalid_multipart", None),
    ],
)
async def test_malformed_forms(body: bytes, status: int, code: str, field: str | None) -> None:
    with pytest.raises(ApiError) as info:
        await read(body)
    assert (info.value.status, info.value.code, info.value.field) == (status, code, field)


async def test_a_content_type_without_boundary_is_400() -> None:
    with pytest.raises(ApiError) as info:
        await read_form(chunks_of(END), "multipart/form-data", FILES, TEXTS, 8)
    assert info.value.status == 400 and "boundary" in info.value.message
