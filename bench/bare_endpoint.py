"""The baseline of bench/read.py: a bare FastAPI endpoint serving fixed bytes the way megcal serves the active geometry.

The same body, ETag and Cache-Control, the same If-None-Match rule and 304,
under uvicorn with the same defaults as ``megcal serve`` (uvloop,
httptools, no access log); no authentication, no database, no middleware.

    .venv/bin/python bench/bare_endpoint.py BODY_FILE ETAG PORT
"""

from __future__ import annotations

import sys
from pathlib import Path

import uvicorn
from fastapi import FastAPI, Request, Response

body_file, etag, port = sys.argv[1], sys.argv[2], int(sys.argv[3])
BODY = Path(body_file).read_bytes()
HEADERS = {"ETag": etag, "Cache-Control": "no-cache"}
app = FastAPI()


@app.get("/v1/devices/{device_id}/calibrations/active")
async def active(device_id: str, request: Request) -> Response:
    if_none_match = request.headers.get("if-none-match")
    if if_none_match is not None and etag in {t.strip().removeprefix("W/") for t in if_none_match.split(",")}:
        return Response(status_code=304, headers=HEADERS)
    return Response(BODY, media_type="application/json", headers=HEADERS)


if __name__ == "__main__":
    uvicorn.run(app, host="127.0.0.1", port=port, access_log=False, log_level="warning")
