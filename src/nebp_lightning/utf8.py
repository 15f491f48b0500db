"""JSON inputs must be UTF-8 (RFC 8259): find the first byte that is not, anywhere in a file.

msgspec checks the strings it decodes but skips unknown fields and the raw slices it hands back unchecked, and
the devkit's `json.load` reports a position within a read buffer, not within the file. So every JSON input
(detection files, nuScenes tables, splits.json, tracking submissions, parameter files) is checked first,
in chunks, and refused with the file and the byte offset of the first invalid sequence (and its line).
An ASCII chunk costs one `isascii` scan; only chunks with other bytes go through the UTF-8 decoder.
"""

from __future__ import annotations

import codecs
from pathlib import Path
from typing import Iterable, Iterator

from nebp_lightning.errors import UserError

CHUNK_BYTES = 1 << 24


def first_invalid_utf8(chunks: Iterable[bytes]) -> tuple[int, int] | None:
    """(byte offset, line number from 1) of the first invalid UTF-8 sequence in the concatenated chunks (a
    sequence cut off by the end counts), None when they are valid UTF-8."""
    decoder = codecs.getincrementaldecoder("utf-8")()
    start, lines = 0, 1
    for chunk in chunks:
        pending = len(decoder.getstate()[0])  # the start of a multi-byte sequence left by the previous chunk
        if not (pending == 0 and chunk.isascii()):
            try:
                decoder.decode(chunk)
            except UnicodeDecodeError as error:
                offset = start - pending + error.start
                return offset, lines + chunk.count(b"\n", 0, max(offset - start, 0))
        start += len(chunk)
        lines += chunk.count(b"\n")
    pending = len(decoder.getstate()[0])
    if pending:
        return start - pending, lines
    return None


def _chunks(data: bytes) -> Iterator[bytes]:
    view = memoryview(data)
    for start in range(0, len(data), CHUNK_BYTES):
        yield bytes(view[start:start + CHUNK_BYTES])


def _file_chunks(path: Path) -> Iterator[bytes]:
    with path.open("rb") as file:
        while chunk := file.read(CHUNK_BYTES):
            yield chunk


def check_utf8(path: str | Path, data: bytes | None = None, error: type[UserError] = UserError) -> None:
    """Raise `error` naming the file, the byte offset and the line of the first invalid UTF-8 sequence in
    `data` (the file's bytes already read) or in the file itself (read in chunks)."""
    path = Path(path)
    if data is not None and data.isascii():
        return
    found = first_invalid_utf8(_file_chunks(path) if data is None else _chunks(data))
    if found is None:
        return
    offset, line = found
    if data is not None:
        byte = data[offset]
    else:
        with path.open("rb") as file:
            file.seek(offset)
            byte = file.read(1)[0]
    raise error(f"{path}: not valid UTF-8 at byte offset {offset} (line {line}, byte 0x{byte:02x}): a JSON file "
                f"must be UTF-8 text (RFC 8259); re-encode the file or fix the string there")
