"""A response streamed from a file descriptor the route already opened (and checked) itself.

Serving by path would open the file a second time, after the check: a link or FIFO put there in
between would be what is sent. The descriptor is closed when the body is sent, or when the client
went away first.
"""

from __future__ import annotations

import os

from fastapi.responses import StreamingResponse
from starlette.background import BackgroundTask

from labd.core.safefiles import FileChunks


def fd_response(fd: int, *, media_type: str, headers: dict[str, str] | None = None) -> StreamingResponse:
    """The whole regular file behind ``fd`` (its size as Content-Length); takes ownership of ``fd``."""
    size = os.fstat(fd).st_size
    body = FileChunks(fd, limit=size)
    return StreamingResponse(
        body,
        media_type=media_type,
        headers={**(headers or {}), "Content-Length": str(size)},
        background=BackgroundTask(body.close),
    )
