"""A streaming ``multipart/form-data`` reader that keeps the parts in memory.

Starlette's ``request.form()`` spools every file over 1 MB to a temporary file and reads it back;
for a batch of six depth maps that was 40 ms of an acknowledgement. The body is already bounded
by the service's size limit, so the parts are collected in memory with python-multipart's
low-level parser (about 5 ms for 10 MB).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from dataclasses import dataclass, field

from python_multipart.multipart import MultipartParser, MultipartState, parse_options_header


class MultipartError(Exception):
    """A body that is not well-formed multipart/form-data."""


@dataclass
class Part:
    name: str
    filename: str | None
    data: bytearray = field(default_factory=bytearray)


async def read_multipart(content_type: str, chunks: AsyncIterator[bytes], max_parts: int) -> list[Part]:
    """Every part of the body, in order. Raises :class:`MultipartError` on a malformed body."""
    ctype, params = parse_options_header(content_type)
    if ctype != b"multipart/form-data":
        raise MultipartError(
            f"expected multipart/form-data, got {ctype.decode(errors='replace') or 'nothing'}"
        )
    boundary = params.get(b"boundary")
    if not boundary:
        raise MultipartError("the content type has no boundary")
    parts: list[Part] = []
    headers: dict[bytes, bytes] = {}
    name_buf = bytearray()
    value_buf = bytearray()
    current: list[Part] = []

    def on_part_begin() -> None:
        headers.clear()

    def on_header_field(data: bytes, start: int, end: int) -> None:
        name_buf.extend(data[start:end])

    def on_header_value(data: bytes, start: int, end: int) -> None:
        value_buf.extend(data[start:end])

    def on_header_end() -> None:
        headers[bytes(name_buf).lower()] = bytes(value_buf)
        name_buf.clear()
        value_buf.clear()

    def on_headers_finished() -> None:
        disposition, opts = parse_options_header(headers.get(b"content-disposition", b""))
        if disposition != b"form-data" or b"name" not in opts:
            raise MultipartError("a part has no Content-Disposition: form-data; name=...")
        if len(parts) >= max_parts:
            raise MultipartError(f"more than {max_parts} parts")
        filename = opts.get(b"filename")
        part = Part(
            name=opts[b"name"].decode("utf-8", errors="replace"),
            filename=None if filename is None else filename.decode("utf-8", errors="replace"),
        )
        parts.append(part)
        current[:] = [part]

    def on_part_data(data: bytes, start: int, end: int) -> None:
        current[0].data.extend(data[start:end])

    parser = MultipartParser(
        boundary,
        {
            "on_part_begin": on_part_begin,
            "on_header_field": on_header_field,
            "on_header_value": on_header_value,
            "on_header_end": on_header_end,
            "on_headers_finished": on_headers_finished,
            "on_part_data": on_part_data,
        },
    )
    try:
        async for chunk in chunks:
            if chunk:
                parser.write(chunk)
        parser.finalize()
    except MultipartError:
        raise
    except Exception as exc:  # python-multipart's own parse errors
        raise MultipartError(str(exc)) from exc
    if parser.state != MultipartState.END:
        raise MultipartError("the body ends before the closing boundary (truncated)")
    return parts
