"""``python -m tests.support.slow_server SLOW_S PORT``: ``panoloc serve`` on 127.0.0.1:PORT
whose upload staging copies 64 KiB and then sleeps ``SLOW_S`` seconds, chunk after chunk, so
that a test can SIGKILL the server while an upload is half-staged in ``data_dir/tmp``.
Settings come from the environment, as for ``panoloc serve``. Test-only: production code has
no such hook."""

from __future__ import annotations

import asyncio
import sys

import uvicorn

from app.core.config import get_settings
from app.main import create_app
from app.services import uploads

STAGE_CHUNK_BYTES = 64 * 1024


def main(slow_s: float, port: int) -> None:
    real_stage_upload = uploads.stage_upload

    async def slow_stage_upload(read, settings):
        async def slow_read(n: int) -> bytes:
            chunk = await read(min(n, STAGE_CHUNK_BYTES))
            await asyncio.sleep(slow_s)
            return chunk

        return await real_stage_upload(slow_read, settings)

    uploads.stage_upload = slow_stage_upload  # the route looks it up on the module
    uvicorn.run(create_app(get_settings()), host="127.0.0.1", port=port, log_level="warning")


if __name__ == "__main__":
    main(float(sys.argv[1]), int(sys.argv[2]))
